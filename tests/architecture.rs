//! The layering rules of ARCHITECTURE.md, held by walking the library's source.
//!
//! Every `crate::MODULE` path in a module's code (its `use` lines and inline paths alike;
//! comments, strings and `#[cfg(test)]` items left out) must name a module the table
//! below lets it import. The table is the one in ARCHITECTURE.md; a new edge is a design
//! decision made there and here together. Within `control`, `gateway` and `server` the
//! files' imports of each other (`super::NAME`) must not form a circle either.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What each top-level module of the library may import. A module absent from the table
/// fails the test: every room is placed on purpose.
const ALLOWED: &[(&str, &[&str])] = &[
    // Maths and frames.
    ("geom", &[]),
    ("frames", &["geom"]),
    ("plot", &[]),
    // Background threads' OS priority.
    ("priority", &[]),
    // The pursuit core: the paper's environment, the policies.
    ("arena", &["geom"]),
    ("pursuit", &["arena", "geom"]),
    ("policy", &["pursuit"]),
    // The control law.
    ("control", &["arena", "frames", "geom", "policy", "pursuit"]),
    // Edges: the wire and the files.
    ("link", &["frames"]),
    ("mocap", &[]),
    ("foxglove", &["arena", "control"]),
    ("record", &["arena", "control", "foxglove", "plot"]),
    // The simulated fleet: a stranger to the gateway, met only on the wire.
    (
        "sim",
        &[
            "arena", "control", "frames", "geom", "link", "mocap", "policy", "pursuit",
        ],
    ),
    // The gateway: the fleet, missions, the supervisor.
    (
        "gateway",
        &[
            "arena", "control", "foxglove", "frames", "geom", "link", "mocap", "policy", "pursuit",
            "record",
        ],
    ),
    // Experiments.
    ("conformance", &["arena", "geom", "policy", "pursuit"]),
    (
        "counterfactual",
        &["arena", "geom", "policy", "pursuit", "record"],
    ),
    (
        "analysis",
        &["arena", "counterfactual", "geom", "policy", "pursuit"],
    ),
    (
        "validate",
        &[
            "arena", "control", "frames", "geom", "policy", "pursuit", "sim",
        ],
    ),
    ("train", &["arena", "geom", "plot", "policy", "pursuit"]),
    ("sweep", &["arena", "plot", "train"]),
    (
        "generalise",
        &[
            "arena", "geom", "policy", "pursuit", "sweep", "train", "validate",
        ],
    ),
    (
        "campaign",
        &[
            "arena", "gateway", "policy", "priority", "pursuit", "validate",
        ],
    ),
    // Wiring: the loopback fleet for a gateway config, the web server.
    ("loopback", &["arena", "gateway", "sim"]),
    (
        "server",
        &[
            "arena",
            "campaign",
            "control",
            "counterfactual",
            "foxglove",
            "gateway",
            "geom",
            "loopback",
            "policy",
            "priority",
            "record",
            "sim",
            "validate",
        ],
    ),
];

/// Modules whose files must not import each other in a circle.
const ACYCLIC_WITHIN: &[&str] = &["control", "gateway", "server"];

/// A `crate::` path found in code: where, and the top-level module (and, for `super::`
/// and `crate::SAME::`, the sibling) it names.
#[derive(Debug, Clone, PartialEq)]
struct Use {
    file: PathBuf,
    line: usize,
    module: String,
    /// The top-level module it names.
    target: String,
    /// The file-level submodule of `module` it names, if it names a sibling.
    sibling: Option<String>,
}

/// `text` with comments, string and char literals blanked (newlines kept, so that line
/// numbers stay), and every `#[cfg(test)]` item removed.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    let blank = |out: &mut Vec<u8>, c: u8| out.push(if c == b'\n' { b'\n' } else { b' ' });
    while i < b.len() {
        let c = b[i];
        let next = b.get(i + 1).copied();
        if c == b'/' && next == Some(b'/') {
            while i < b.len() && b[i] != b'\n' {
                out.push(b' ');
                i += 1;
            }
        } else if c == b'/' && next == Some(b'*') {
            let mut depth = 0;
            while i < b.len() {
                if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
                    depth += 1;
                    out.extend(b"  ");
                    i += 2;
                } else if b[i] == b'*' && b.get(i + 1) == Some(&b'/') {
                    depth -= 1;
                    out.extend(b"  ");
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    blank(&mut out, b[i]);
                    i += 1;
                }
            }
        } else if c == b'r' && (next == Some(b'"') || next == Some(b'#')) && !ident_before(b, i) {
            // A raw string: r"…", r#"…"#.
            let mut j = i + 1;
            let mut hashes = 0;
            while b.get(j) == Some(&b'#') {
                hashes += 1;
                j += 1;
            }
            if b.get(j) != Some(&b'"') {
                out.push(c);
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"')
                .chain(std::iter::repeat_n(b'#', hashes))
                .collect();
            let mut k = j + 1;
            while k < b.len() && !b[k..].starts_with(&close) {
                k += 1;
            }
            let end = (k + close.len()).min(b.len());
            for &x in &b[i..end] {
                blank(&mut out, x);
            }
            i = end;
        } else if c == b'"' {
            out.push(b' ');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    blank(&mut out, b[i]);
                    i += 1;
                }
                if i < b.len() {
                    blank(&mut out, b[i]);
                    i += 1;
                }
            }
            out.push(b' ');
            i += 1;
        } else if c == b'\'' {
            // A char literal ('x', '\n', '\u{..}'), or else a lifetime.
            let lit_end = if next == Some(b'\\') {
                b[i + 2..]
                    .iter()
                    .position(|&x| x == b'\'')
                    .map(|p| i + 2 + p)
            } else {
                let ch = text[i + 1..].chars().next();
                ch.and_then(|ch| {
                    let e = i + 1 + ch.len_utf8();
                    (b.get(e) == Some(&b'\'')).then_some(e)
                })
            };
            match lit_end {
                Some(e) => {
                    for &x in &b[i..=e] {
                        blank(&mut out, x);
                    }
                    i = e + 1;
                }
                None => {
                    out.push(c);
                    i += 1;
                }
            }
        } else {
            out.push(c);
            i += 1;
        }
    }
    let code = String::from_utf8(out).expect("blanking keeps UTF-8 (whole characters only)");
    strip_test_items(&code)
}

fn ident_before(b: &[u8], i: usize) -> bool {
    i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_')
}

/// Removes every item marked `#[cfg(test)]` (a `mod tests { … }`, a function, a `use`):
/// from the attribute to the item's closing brace or semicolon, whichever ends it.
fn strip_test_items(code: &str) -> String {
    let mut out = String::with_capacity(code.len());
    let mut rest = code;
    while let Some(at) = rest.find("#[cfg(test)]") {
        out.push_str(&rest[..at]);
        let item = &rest[at..];
        let mut depth = 0usize;
        let mut end = item.len();
        for (k, ch) in item.char_indices().skip("#[cfg(test)]".len()) {
            match ch {
                '{' => depth += 1,
                '}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        end = k + 1;
                        break;
                    }
                }
                ';' if depth == 0 => {
                    end = k + 1;
                    break;
                }
                _ => {}
            }
        }
        out.extend(
            item[..end]
                .chars()
                .map(|c| if c == '\n' { '\n' } else { ' ' }),
        );
        rest = &item[end..];
    }
    out.push_str(rest);
    out
}

/// The module path of a library source file (`src/gateway/runner.rs` → `gateway::runner`,
/// `src/gateway/mod.rs` → `gateway`); empty for the crate root.
fn module_path(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if parts.last().is_some_and(|l| l == "mod") {
        parts.pop();
    }
    if parts.len() == 1 && (parts[0] == "lib" || parts[0] == "main") {
        parts.clear();
    }
    parts
}

/// The top-level module and file-level submodule of a library source file
/// (`src/gateway/runner.rs` → `gateway`, `runner`); `None` for the crate root.
fn place(rel: &Path) -> Option<(String, Option<String>)> {
    let path = module_path(rel);
    let top = path.first()?.clone();
    Some((top, path.get(1).cloned()))
}

/// Every `crate::…` and `super::…` path in `text`, the source of `rel`, resolved to the
/// top-level module it names (and the file-level submodule, within the same one).
fn uses(rel: &Path, text: &str) -> Vec<Use> {
    let Some((module, _)) = place(rel) else {
        return Vec::new();
    };
    let here = module_path(rel);
    let code = code_only(text);
    let mut found = Vec::new();
    for (n, line) in code.lines().enumerate() {
        for (head, names) in path_starts(line) {
            // The absolute module path the use names.
            let mut path: Vec<&str> = Vec::new();
            let mut rest = names.as_slice();
            if head == "super" {
                let mut up = 1;
                while rest.first() == Some(&"super") {
                    up += 1;
                    rest = &rest[1..];
                }
                if up > here.len() {
                    continue;
                }
                path.extend(here[..here.len() - up].iter().map(String::as_str));
            }
            path.extend(rest.iter().copied());
            let Some(target) = path.first() else { continue };
            let sibling = (*target == module)
                .then(|| path.get(1).map(|s| s.to_string()))
                .flatten();
            found.push(Use {
                file: rel.to_path_buf(),
                line: n + 1,
                module: module.clone(),
                target: target.to_string(),
                sibling,
            });
        }
    }
    found
}

/// Each `crate::a::b…` or `super::a…` in a line of code: its head and the names after it
/// (up to the first that is not a lower-case module-like name, or a `{` group).
fn path_starts(line: &str) -> Vec<(&'static str, Vec<&str>)> {
    let mut v = Vec::new();
    for head in ["crate", "super"] {
        let pat = format!("{head}::");
        let mut from = 0;
        while let Some(p) = line[from..].find(&pat) {
            let at = from + p;
            from = at + pat.len();
            let b = line.as_bytes();
            if at > 0
                && (b[at - 1].is_ascii_alphanumeric() || b[at - 1] == b'_' || b[at - 1] == b':')
            {
                continue;
            }
            let names: Vec<&str> = line[from..]
                .split("::")
                .map(|s| {
                    let end = s
                        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                        .unwrap_or(s.len());
                    &s[..end]
                })
                .take_while(|s| !s.is_empty())
                .collect();
            v.push((if head == "crate" { "crate" } else { "super" }, names));
        }
    }
    v
}

/// Every violation of the table, and every import circle among files, in `files`
/// (paths relative to `src/`, with their text).
fn check(files: &[(PathBuf, String)]) -> Vec<String> {
    let allowed: BTreeMap<&str, BTreeSet<&str>> = ALLOWED
        .iter()
        .map(|(m, deps)| (*m, deps.iter().copied().collect()))
        .collect();
    let mut errors = Vec::new();
    let mut within: BTreeMap<String, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
    let mut seen_modules = BTreeSet::new();
    let mut used: BTreeSet<(String, String)> = BTreeSet::new();
    for (rel, text) in files {
        let Some((module, sub)) = place(rel) else {
            continue;
        };
        seen_modules.insert(module.clone());
        let Some(ok) = allowed.get(module.as_str()) else {
            errors.push(format!(
                "src/{}: module `{module}` is not in the layering table (ARCHITECTURE.md)",
                rel.display()
            ));
            continue;
        };
        for u in uses(rel, text) {
            if u.target == module {
                if let (Some(from), Some(to)) = (&sub, &u.sibling) {
                    if from != to {
                        within
                            .entry(module.clone())
                            .or_default()
                            .entry(from.clone())
                            .or_default()
                            .insert(to.clone());
                    }
                }
                continue;
            }
            used.insert((module.clone(), u.target.clone()));
            if !ok.contains(u.target.as_str()) {
                errors.push(format!(
                    "src/{}:{}: `{}` may not import `{}` (ARCHITECTURE.md: {} imports only {:?})",
                    u.file.display(),
                    u.line,
                    u.module,
                    u.target,
                    u.module,
                    ok
                ));
            }
        }
    }
    for (m, deps) in ALLOWED {
        if !seen_modules.contains(*m) {
            errors.push(format!(
                "the layering table names `{m}`, which has no source"
            ));
        }
        // The table says what is, not what might be: an edge no code uses is stale.
        for d in *deps {
            if !used.contains(&(m.to_string(), d.to_string())) {
                errors.push(format!(
                    "the layering table lets `{m}` import `{d}`, which it does not: drop the edge"
                ));
            }
        }
    }
    for m in ACYCLIC_WITHIN {
        if let Some(g) = within.get(*m) {
            if let Some(cycle) = find_cycle(g) {
                errors.push(format!(
                    "files of `{m}` import each other in a circle: {}",
                    cycle.join(" → ")
                ));
            }
        }
    }
    errors
}

/// A circle in `g` (node → nodes it imports), as the nodes round it, if there is one.
fn find_cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let from = stack.iter().position(|s| s == m).unwrap_or(0);
                    let mut c = stack[from..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, g, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in g.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(n, g, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

fn sources() -> Vec<(PathBuf, String)> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut out = Vec::new();
    let mut dirs = vec![src.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).expect("src/ is readable") {
            let p = e.expect("a directory entry").path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let rel = p.strip_prefix(&src).expect("under src/").to_path_buf();
                // The binary's command files use `dacoop::`, not `crate::`: the CLI is the
                // top, free to use anything.
                if rel.starts_with("cli") {
                    continue;
                }
                let text = std::fs::read_to_string(&p).expect("source is UTF-8");
                out.push((rel, text));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn the_library_keeps_its_layers() {
    let files = sources();
    assert!(files.len() > 50, "found only {} source files", files.len());
    let errors = check(&files);
    assert!(errors.is_empty(), "layering broken:\n{}", errors.join("\n"));
}

#[test]
fn a_forbidden_use_is_caught_with_its_file_and_line() {
    let mut files = sources();
    files.push((
        PathBuf::from("control/oops.rs"),
        "//! A pure module.\n\nuse crate::geom::Vec2;\nuse crate::gateway::config::GatewayConfig;\n"
            .into(),
    ));
    let errors = check(&files);
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert!(
        errors[0].starts_with("src/control/oops.rs:4: `control` may not import `gateway`"),
        "{}",
        errors[0]
    );
    // The same path in a comment, a string or a test module is not an import.
    let quiet = "// crate::gateway::x\nconst S: &str = \"crate::gateway::x\";\n\
                 #[cfg(test)]\nmod tests {\n    use crate::gateway::config::GatewayConfig;\n}\n";
    assert!(uses(Path::new("control/quiet.rs"), quiet).is_empty());
    // Inline paths count as much as `use` lines.
    let inline = "fn f() { let _ = crate::server::App::default(); }\n";
    let u = uses(Path::new("sim/inline.rs"), inline);
    assert_eq!(u.len(), 1);
    assert_eq!(u[0].target, "server");
}

#[test]
fn a_circle_of_files_is_caught() {
    let mut files = sources();
    files.push((
        PathBuf::from("server/loop_a.rs"),
        "use super::loop_b::B;\npub struct A;\n".into(),
    ));
    files.push((
        PathBuf::from("server/loop_b.rs"),
        "use super::loop_a::A;\npub struct B;\n".into(),
    ));
    let errors = check(&files);
    assert!(
        errors.iter().any(
            |e| e.contains("files of `server` import each other in a circle")
                && e.contains("loop_a")
                && e.contains("loop_b")
        ),
        "{errors:?}"
    );
}

#[test]
fn the_table_has_no_circle_and_matches_the_architecture_document() {
    let g: BTreeMap<String, BTreeSet<String>> = ALLOWED
        .iter()
        .map(|(m, d)| (m.to_string(), d.iter().map(|s| s.to_string()).collect()))
        .collect();
    assert_eq!(find_cycle(&g), None, "the table itself has a circle");
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("ARCHITECTURE.md"))
            .expect("ARCHITECTURE.md");
    for (m, deps) in ALLOWED {
        let row = doc
            .lines()
            .find(|l| l.starts_with(&format!("| `{m}` |")))
            .unwrap_or_else(|| panic!("ARCHITECTURE.md has no table row for `{m}`"));
        let last = row.trim_end_matches('|').rsplit('|').next().unwrap_or("");
        let listed: BTreeSet<&str> = last.split('`').skip(1).step_by(2).collect();
        let want: BTreeSet<&str> = deps.iter().copied().collect();
        assert_eq!(listed, want, "ARCHITECTURE.md's row for `{m}`: {row}");
    }
}
