//! The policies missions fly, loaded once per distinct model and shared.
//!
//! A mission's `policy` is `default`, `apf`, the configured policy, or the name of a model
//! file under `[server] policies_dir`: no absolute paths, no `..`, nothing that resolves
//! outside the directory, regular files only (checked before the file is opened, so a
//! FIFO or device never blocks a thread). A model file is read once into memory and
//! parsed from there.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use crate::gateway::config::GatewayConfig;
use crate::policy::{OnnxPolicy, Policy, PolicyError};

/// The largest model file read (bytes).
pub const MAX_MODEL_BYTES: u64 = 64 << 20;

/// Which model: one entry per distinct file version.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Key {
    /// The config's own `policy` (trusted: the operator chose it).
    Configured,
    /// The built-in trained policy.
    Default,
    /// A file under the policies directory, by its canonical path and identity.
    File {
        path: PathBuf,
        dev: u64,
        ino: u64,
        len: u64,
        modified: Option<SystemTime>,
    },
}

type Slot = Arc<tokio::sync::OnceCell<Arc<dyn Policy>>>;

/// Loaded policies by model. Loading happens once per key, even when missions ask for it
/// at the same time; a failed load is not kept.
#[derive(Default)]
pub struct Cache {
    slots: Mutex<HashMap<Key, Slot>>,
}

/// Why a mission's `policy` was refused (a 400; the message is for the caller).
#[derive(Debug, thiserror::Error)]
#[error("policy: {0}")]
pub struct Refused(pub String);

/// Where the requested name points, checked before anything is opened.
fn resolve(dir: &Path, name: &str) -> Result<(PathBuf, std::fs::Metadata), Refused> {
    let shown = dir.display();
    let rel = Path::new(name);
    let plain = !name.is_empty()
        && rel
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if !plain {
        return Err(Refused(format!(
            "'{name}': expected default, apf, or a model file name under the policies \
             directory ({shown}); absolute paths and '..' are refused"
        )));
    }
    let root = dir.canonicalize().map_err(|e| {
        Refused(format!(
            "'{name}': the policies directory {shown} cannot be used: {e} (serve --policies DIR)"
        ))
    })?;
    let full = root
        .join(rel)
        .canonicalize()
        .map_err(|_| Refused(format!("'{name}': no such model in {shown}")))?;
    if !full.starts_with(&root) {
        return Err(Refused(format!(
            "'{name}' resolves outside the policies directory {shown}"
        )));
    }
    let meta =
        std::fs::metadata(&full).map_err(|e| Refused(format!("'{name}': cannot read it: {e}")))?;
    if !meta.is_file() {
        return Err(Refused(format!(
            "'{name}' is not a regular file (a model must be an ONNX file)"
        )));
    }
    Ok((full, meta))
}

fn file_key(path: PathBuf, meta: &std::fs::Metadata) -> Key {
    use std::os::unix::fs::MetadataExt;
    Key::File {
        path,
        dev: meta.dev(),
        ino: meta.ino(),
        len: meta.len(),
        modified: meta.modified().ok(),
    }
}

/// Opens the file once, checks it is still a regular file, reads it into memory and parses
/// it from there.
fn load_file(name: &str, path: &Path) -> Result<Arc<dyn Policy>, Refused> {
    let f =
        std::fs::File::open(path).map_err(|e| Refused(format!("'{name}': cannot open it: {e}")))?;
    let meta = f
        .metadata()
        .map_err(|e| Refused(format!("'{name}': cannot read it: {e}")))?;
    if !meta.is_file() {
        return Err(Refused(format!("'{name}' is not a regular file")));
    }
    if meta.len() > MAX_MODEL_BYTES {
        return Err(Refused(format!(
            "'{name}': {} bytes, more than the {MAX_MODEL_BYTES} a model may have",
            meta.len()
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    f.take(MAX_MODEL_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| Refused(format!("'{name}': cannot read it: {e}")))?;
    let p = OnnxPolicy::from_bytes(name, &bytes).map_err(|e| Refused(e.to_string()))?;
    Ok(Arc::new(p))
}

impl Cache {
    /// The policy for a mission's `requested` spec (`None`: the configured one), loaded on
    /// first use and checked for the fleet's `k` neighbours per pursuer.
    pub async fn get(
        &self,
        cfg: &GatewayConfig,
        requested: Option<&str>,
        k: usize,
    ) -> Result<Arc<dyn Policy>, Refused> {
        let spec = requested.unwrap_or(&cfg.policy).to_string();
        let (lambda, eta) = (cfg.apf_lambda, cfg.apf_eta);
        if spec == "apf" {
            // Nothing to load: a pair of numbers.
            return crate::policy::from_spec("apf", lambda, eta, false)
                .map_err(|e| Refused(e.to_string()));
        }
        let dir = cfg.server.policies_dir.clone();
        let configured = cfg.policy.clone();
        let name = spec.clone();
        // Resolving touches the filesystem: off the runtime.
        let (key, file) = tokio::task::spawn_blocking(move || {
            if name == crate::policy::DEFAULT_SPEC {
                Ok((Key::Default, None))
            } else if name == configured {
                Ok((Key::Configured, None))
            } else {
                let (path, meta) = resolve(&dir, &name)?;
                Ok((file_key(path.clone(), &meta), Some(path)))
            }
        })
        .await
        .map_err(|e| Refused(e.to_string()))??;
        let slot = {
            let mut slots = super::lock(&self.slots);
            let known = slots.get(&key).cloned();
            match known {
                Some(s) => s,
                None => {
                    // A changed file replaces its older versions.
                    if let Key::File { path, .. } = &key {
                        slots.retain(|k, _| !matches!(k, Key::File { path: p, .. } if p == path));
                    }
                    slots.entry(key).or_default().clone()
                }
            }
        };
        let policy = slot
            .get_or_try_init(|| async move {
                tokio::task::spawn_blocking(move || {
                    let p = match &file {
                        Some(path) => load_file(&spec, path)?,
                        None => crate::policy::from_spec(&spec, lambda, eta, false)
                            .map_err(|e| Refused(e.to_string()))?,
                    };
                    p.runner(k)
                        .map_err(|e: PolicyError| Refused(e.to_string()))?;
                    Ok::<_, Refused>(p)
                })
                .await
                .map_err(|e| Refused(e.to_string()))?
            })
            .await?;
        Ok(policy.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_outside_the_directory_and_non_files_are_refused_before_opening() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("m.onnx"), b"not a model").unwrap();
        std::fs::create_dir(d.join("sub")).unwrap();
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("o.onnx"), b"x").unwrap();
        std::os::unix::fs::symlink(outside.path().join("o.onnx"), d.join("link.onnx")).unwrap();
        assert!(resolve(d, "m.onnx").is_ok());
        assert!(resolve(d, "./m.onnx").is_ok());
        for (name, why) in [
            ("/etc/passwd", "absolute"),
            ("../m.onnx", "'..'"),
            ("sub/../m.onnx", "'..'"),
            ("", "expected default"),
            ("sub", "not a regular file"),
            ("nope.onnx", "no such model"),
            ("link.onnx", "outside"),
        ] {
            let e = resolve(d, name).unwrap_err().to_string();
            assert!(e.contains(why), "{name}: {e}");
        }
    }

    #[tokio::test]
    async fn each_model_is_loaded_once_and_shared() {
        let dir = tempfile::tempdir().unwrap();
        let model = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/fixtures/policies/default.onnx"
        );
        std::fs::copy(model, dir.path().join("m.onnx")).unwrap();
        let mut cfg = GatewayConfig::builtin();
        cfg.server.policies_dir = dir.path().to_path_buf();
        let cache = Cache::default();
        let a = cache.get(&cfg, None, 2).await.unwrap();
        let b = cache.get(&cfg, Some("default"), 2).await.unwrap();
        assert!(Arc::ptr_eq(&a, &b), "the configured default is loaded once");
        let m1 = cache.get(&cfg, Some("m.onnx"), 2).await.unwrap();
        let m2 = cache.get(&cfg, Some("./m.onnx"), 2).await.unwrap();
        assert!(Arc::ptr_eq(&m1, &m2), "one model file, one policy");
        assert!(!Arc::ptr_eq(&a, &m1));
        assert!(cache.get(&cfg, Some("/etc/passwd"), 2).await.is_err());
    }
}
