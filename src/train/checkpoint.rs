//! Resumable checkpoints: one safetensors file holding the networks, Adam's moments and
//! the replay memory, with the run's counters, schedules and random-stream positions as
//! JSON in its metadata. Written to a temporary file and renamed, so a crash leaves the
//! previous checkpoint whole.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use super::net::LearnerState;
use super::replay::Replay;
use crate::policy::export::NetWeights;

const RUN_KEY: &str = "dacoop.run";
/// The prefix of [`save`]'s `extra` tensors.
const EXTRA: &str = "extra";
const NETS: [&str; 4] = ["online", "target", "adam_m", "adam_v"];

/// The replay's arrays as read back.
pub struct ReplayArrays {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<u8>,
    pub rewards: Vec<f32>,
    pub done: Vec<u8>,
    pub priorities: Vec<f64>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `run` (JSON), the learner, the replay (an off-policy learner's) and `extra`
/// flat tensors (`name`, values: MAAC's critic) to `path` atomically.
pub fn save(
    path: &Path,
    run: &str,
    learner: &LearnerState,
    replay: Option<&Replay>,
    extra: &[(&str, &[f32])],
) -> Result<(), String> {
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let nets = [
        &learner.online,
        &learner.target,
        &learner.adam_m,
        &learner.adam_v,
    ];
    for (prefix, w) in NETS.iter().zip(nets) {
        for (name, (shape, data)) in &w.tensors {
            owned.push((
                format!("{prefix}/{name}"),
                Dtype::F32,
                shape.clone(),
                f32_bytes(data),
            ));
        }
    }
    for (name, data) in extra {
        owned.push((
            format!("{EXTRA}/{name}"),
            Dtype::F32,
            vec![data.len()],
            f32_bytes(data),
        ));
    }
    if let Some(replay) = replay {
        push_replay(&mut owned, replay);
    }
    let views = owned
        .iter()
        .map(|(name, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes).map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let meta = HashMap::from([(RUN_KEY.to_string(), run.to_string())]);
    let tmp = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(views, Some(meta), &tmp)
        .map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

type Owned = Vec<(String, Dtype, Vec<usize>, Vec<u8>)>;

fn push_replay(owned: &mut Owned, replay: &Replay) {
    let n = replay.len();
    let w = replay.width();
    owned.push((
        "replay/obs".into(),
        Dtype::F32,
        vec![n, w],
        f32_bytes(&replay.obs),
    ));
    owned.push((
        "replay/next_obs".into(),
        Dtype::F32,
        vec![n, w],
        f32_bytes(&replay.next_obs),
    ));
    owned.push((
        "replay/rewards".into(),
        Dtype::F32,
        vec![n],
        f32_bytes(&replay.rewards),
    ));
    owned.push((
        "replay/actions".into(),
        Dtype::U8,
        vec![n],
        replay.actions.clone(),
    ));
    owned.push((
        "replay/done".into(),
        Dtype::U8,
        vec![n],
        replay.done.clone(),
    ));
    owned.push((
        "replay/priorities".into(),
        Dtype::F64,
        vec![n],
        f64_bytes(&replay.priorities()),
    ));
}

/// What [`load`] reads back.
pub struct Loaded {
    pub run: String,
    pub learner: LearnerState,
    /// The replay, when the checkpoint holds one.
    pub replay: Option<ReplayArrays>,
    /// The `extra` tensors, by name.
    pub extra: HashMap<String, Vec<f32>>,
}

/// Reads a checkpoint: the run JSON, the learner, the replay arrays and the extra
/// tensors. Errors name what is missing or malformed.
pub fn load(path: &Path) -> Result<Loaded, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let bad = |what: String| format!("checkpoint {}: {what}", path.display());
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let run = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(RUN_KEY))
        .cloned()
        .ok_or_else(|| {
            bad(format!(
                "no {RUN_KEY} metadata: not a dacoop training checkpoint"
            ))
        })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let get = |name: &str, dt: Dtype| -> Result<(Vec<usize>, Vec<u8>), String> {
        let t = st
            .tensor(name)
            .map_err(|_| bad(format!("tensor {name} is missing")))?;
        if t.dtype() != dt {
            return Err(bad(format!(
                "tensor {name} is {:?}, expected {dt:?}",
                t.dtype()
            )));
        }
        Ok((t.shape().to_vec(), t.data().to_vec()))
    };
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let mut nets: Vec<NetWeights> = Vec::new();
    for prefix in NETS {
        let mut w = NetWeights::default();
        for name in st.names() {
            if let Some(param) = name.strip_prefix(&format!("{prefix}/")) {
                let (shape, data) = get(name, Dtype::F32)?;
                w.tensors.insert(param.to_string(), (shape, f32s(&data)));
            }
        }
        w.check()
            .map_err(|e| bad(format!("{prefix} network: {e}")))?;
        nets.push(w);
    }
    let adam_t = serde_json::from_str::<serde_json::Value>(&run)
        .ok()
        .and_then(|v| v.get("adam_t").and_then(|t| t.as_u64()))
        .ok_or_else(|| bad("run metadata has no adam_t".into()))?;
    let mut it = nets.into_iter();
    let (online, target, adam_m, adam_v) = (
        it.next().unwrap_or_default(),
        it.next().unwrap_or_default(),
        it.next().unwrap_or_default(),
        it.next().unwrap_or_default(),
    );
    let has_replay = st.names().iter().any(|n| n.starts_with("replay/"));
    let replay = if has_replay {
        Some(ReplayArrays {
            obs: f32s(&get("replay/obs", Dtype::F32)?.1),
            next_obs: f32s(&get("replay/next_obs", Dtype::F32)?.1),
            rewards: f32s(&get("replay/rewards", Dtype::F32)?.1),
            actions: get("replay/actions", Dtype::U8)?.1,
            done: get("replay/done", Dtype::U8)?.1,
            priorities: get("replay/priorities", Dtype::F64)?
                .1
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
        })
    } else {
        None
    };
    let mut extra = HashMap::new();
    for name in st.names() {
        if let Some(key) = name.strip_prefix(&format!("{EXTRA}/")) {
            extra.insert(key.to_string(), f32s(&get(name, Dtype::F32)?.1));
        }
    }
    Ok(Loaded {
        run,
        learner: LearnerState {
            online,
            target,
            adam_m,
            adam_v,
            adam_t,
        },
        replay,
        extra,
    })
}
