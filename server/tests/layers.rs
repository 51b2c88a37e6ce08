//! The server's layers (`docs/architecture.md`, "Layers"): every `crate::` import points down.
//!
//! A plain text scan of `server/src`: each file's `crate::`, `super::` and child-module paths,
//! in `use` statements (grouped ones expanded) and in code, resolved to the file they name.
//! Comment lines and `#[cfg(test)]` modules are left out: a test may reach up for a fixture.
//! Then, with each top-level module's layer from [`LAYERS`]:
//! - no module imports from a layer above its own, and within its own layer only from a leaf
//!   (a module that imports nothing else of that layer), which also rules out circles;
//! - no circle between top-level modules, and none between the files of one module.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The layers, bottom to top, and the top-level modules in each (`crate` is `lib.rs` and
/// `main.rs`). A new module fails [`every_module_has_a_layer`] until it is given one here.
const LAYERS: &[(&str, &[&str])] = &[
    ("domain", &["domain"]),
    ("rules", &["deployment"]),
    (
        "plumbing",
        &["cli", "tls", "readiness", "telemetry", "hub", "relay"],
    ),
    ("store", &["db"]),
    ("checks", &["error", "auth", "validation", "settings"]),
    ("writer", &["writer"]),
    ("training", &["handles", "trainer"]),
    ("offline", &["replay"]),
    ("tasks", &["tasks"]),
    ("serving", &["state", "api"]),
    ("application", &["startup", "crate"]),
];

/// Source files by their path under `src/` (`writer/group.rs`).
type Tree = BTreeMap<String, String>;
/// Arrows between files, or between top-level modules.
type Graph = BTreeSet<(String, String)>;

#[test]
fn every_module_has_a_layer() {
    assert_eq!(unassigned(&server_tree()), Vec::<String>::new());
}

#[test]
fn every_import_points_down_and_nothing_imports_in_a_circle() {
    let files = file_graph(&server_tree());
    let modules = module_graph(&files);
    assert_eq!(arrows_up(&modules), Vec::<String>::new());
    assert_eq!(circles(&modules), Vec::<String>::new());
    assert_eq!(circles_within_modules(&files), Vec::<String>::new());
}

#[test]
fn the_check_reports_an_added_upward_import_and_a_circle_of_files() {
    let mut tree = server_tree();
    tree.get_mut("db/runs.rs")
        .expect("db/runs.rs exists")
        .push_str("\nuse crate::writer::{Writer, WriteError};\n");
    let files = file_graph(&tree);
    assert_eq!(
        arrows_up(&module_graph(&files)),
        ["db (store) imports writer (writer), a layer above"]
    );

    let mut tree = server_tree();
    tree.get_mut("writer/error.rs")
        .expect("writer/error.rs exists")
        .push_str("\nfn f() { super::group::MAX_GROUP; }\n");
    let circles = circles_within_modules(&file_graph(&tree));
    assert_eq!(circles.len(), 1, "{circles:?}");
    assert!(
        circles[0].starts_with("a circle among writer/") && circles[0].contains("writer/error.rs"),
        "{circles:?}"
    );
}

/// Every `.rs` file of `server/src`.
fn server_tree() -> Tree {
    fn walk(dir: &Path, root: &Path, tree: &mut Tree) {
        for entry in std::fs::read_dir(dir).expect("server/src is readable") {
            let path = entry.expect("a directory entry").path();
            if path.is_dir() {
                walk(&path, root, tree);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let name = path.strip_prefix(root).expect("under src");
                let name = name.to_string_lossy().replace('\\', "/");
                let text = std::fs::read_to_string(&path).expect("a readable source file");
                tree.insert(name, text);
            }
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut tree = Tree::new();
    walk(&root, &root, &mut tree);
    tree
}

/// The layer of a top-level module, as its index in [`LAYERS`].
fn layer(module: &str) -> Option<usize> {
    LAYERS.iter().position(|(_, ms)| ms.contains(&module))
}

/// The top-level module of a file: `writer` for `writer/group.rs`, `crate` for `lib.rs`.
fn top_module(file: &str) -> String {
    match module_path(file).first() {
        Some(first) => first.clone(),
        None => "crate".into(),
    }
}

/// A file's module path: `writer/group.rs` and `writer/group/mod.rs` are `[writer, group]`.
fn module_path(file: &str) -> Vec<String> {
    let stem = file.trim_end_matches(".rs");
    let mut parts: Vec<String> = stem.split('/').map(String::from).collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("mod" | "lib" | "main")
    ) {
        parts.pop();
    }
    parts
}

/// Top-level modules present in the tree but missing from [`LAYERS`], and table entries that
/// name no module.
fn unassigned(tree: &Tree) -> Vec<String> {
    let present: BTreeSet<String> = tree.keys().map(|f| top_module(f)).collect();
    let listed: BTreeSet<String> = LAYERS
        .iter()
        .flat_map(|(_, ms)| ms.iter().map(|m| m.to_string()))
        .collect();
    let missing = present
        .difference(&listed)
        .map(|m| format!("{m} has no layer"));
    let stale = listed
        .difference(&present)
        .map(|m| format!("{m} is not a module"));
    missing.chain(stale).collect()
}

/// Which file imports which, by the paths each file names.
fn file_graph(tree: &Tree) -> Graph {
    let test_only = test_only_files(tree);
    let mut graph = Graph::new();
    for (file, text) in tree.iter().filter(|(f, _)| !test_only.contains(*f)) {
        let code = without_tests_and_comments(text);
        let children = declared_modules(&code);
        let here = module_path(file);
        for path in named_paths(&code, &children) {
            if let Some(target) = resolve(tree, &here, file, &path)
                && target != *file
            {
                graph.insert((file.clone(), target));
            }
        }
    }
    graph
}

/// Arrows between top-level modules.
fn module_graph(files: &Graph) -> Graph {
    files
        .iter()
        .map(|(from, to)| (top_module(from), top_module(to)))
        .filter(|(from, to)| from != to)
        .collect()
}

/// Every arrow that breaks the layer rule, described.
fn arrows_up(modules: &Graph) -> Vec<String> {
    let name = |m: &str| layer(m).map_or("no layer", |l| LAYERS[l].0);
    let is_leaf = |m: &str| {
        !modules
            .iter()
            .any(|(from, to)| from == m && layer(to) == layer(m))
    };
    let mut broken = Vec::new();
    for (from, to) in modules {
        let (a, b) = (name(from), name(to));
        match (layer(from), layer(to)) {
            (Some(lf), Some(lt)) if lt < lf => {}
            (Some(lf), Some(lt)) if lt == lf && is_leaf(to) => {}
            (Some(lf), Some(lt)) if lt == lf => broken.push(format!(
                "{from} ({a}) imports {to}, which is not a leaf of its layer"
            )),
            (Some(_), Some(_)) => {
                broken.push(format!("{from} ({a}) imports {to} ({b}), a layer above"))
            }
            _ => broken.push(format!(
                "{from} ({a}) imports {to} ({b}): give both a layer"
            )),
        }
    }
    broken
}

/// The circles between the files of each top-level module.
fn circles_within_modules(files: &Graph) -> Vec<String> {
    let inside: Graph = files
        .iter()
        .filter(|(from, to)| top_module(from) == top_module(to))
        .cloned()
        .collect();
    circles(&inside)
}

/// Each group of nodes that reach each other (a strongly connected component of two or more).
fn circles(graph: &Graph) -> Vec<String> {
    let mut next: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for (from, to) in graph {
        next.entry(from).or_default().push(to);
    }
    let reach = |start: &str| {
        let (mut seen, mut stack) = (BTreeSet::new(), vec![start]);
        while let Some(node) = stack.pop() {
            for &to in next.get(node).into_iter().flatten() {
                if seen.insert(to) {
                    stack.push(to);
                }
            }
        }
        seen
    };
    let reached: BTreeMap<&str, BTreeSet<&str>> = next.keys().map(|&n| (n, reach(n))).collect();
    let mut groups = BTreeSet::new();
    for (node, from_node) in &reached {
        let group: Vec<&str> = reached
            .iter()
            .filter(|(other, from_other)| from_node.contains(*other) && from_other.contains(node))
            .map(|(other, _)| *other)
            .collect();
        if group.len() > 1 {
            groups.insert(format!("a circle among {}", group.join(", ")));
        }
    }
    groups.into_iter().collect()
}

/// Files declared as `#[cfg(test)] mod name;` (test helpers).
fn test_only_files(tree: &Tree) -> BTreeSet<String> {
    let mut test_only = BTreeSet::new();
    for (file, text) in tree {
        let lines: Vec<&str> = text.lines().map(str::trim).collect();
        for pair in lines.windows(2) {
            if pair[0] == "#[cfg(test)]"
                && let Some(name) = pair[1]
                    .strip_prefix("mod ")
                    .and_then(|r| r.strip_suffix(';'))
            {
                let dir = match file.rsplit_once('/') {
                    Some((dir, _)) if file.ends_with("mod.rs") => format!("{dir}/"),
                    _ if file == "lib.rs" => String::new(),
                    _ => format!("{}/", file.trim_end_matches(".rs")),
                };
                test_only.insert(format!("{dir}{name}.rs"));
                test_only.insert(format!("{dir}{name}/mod.rs"));
            }
        }
    }
    test_only
}

/// The text without comment lines and without `#[cfg(test)] mod ... { ... }` blocks.
fn without_tests_and_comments(text: &str) -> String {
    let mut kept = String::new();
    let mut lines = text.lines().peekable();
    while let Some(line) = lines.next() {
        let trimmed = line.trim();
        if trimmed.starts_with("//") {
            continue;
        }
        let opens_test_module = trimmed == "#[cfg(test)]"
            && lines
                .peek()
                .is_some_and(|next| next.trim().starts_with("mod ") && next.ends_with('{'));
        if opens_test_module {
            let mut depth = 0i64;
            for inner in lines.by_ref() {
                depth += inner.matches('{').count() as i64 - inner.matches('}').count() as i64;
                if depth <= 0 && inner.contains('}') {
                    break;
                }
            }
            continue;
        }
        kept.push_str(line);
        kept.push('\n');
    }
    kept
}

/// The child modules a file declares (`mod name;`, `pub mod name;`).
fn declared_modules(code: &str) -> BTreeSet<String> {
    code.lines()
        .filter_map(|l| {
            let l = l.trim();
            let rest = l.strip_prefix("pub ").unwrap_or(l);
            rest.strip_prefix("mod ")?
                .strip_suffix(';')
                .map(String::from)
        })
        .collect()
}

/// Every path a file names that starts with `crate`, `super` or one of its child modules:
/// those of its `use` statements, grouped ones expanded, and those written in its code.
fn named_paths(code: &str, children: &BTreeSet<String>) -> BTreeSet<String> {
    let ours = |p: &str| {
        let first = p.split("::").next().unwrap_or_default();
        first == "crate" || first == "super" || children.contains(first)
    };
    let mut paths = BTreeSet::new();
    let mut statement = String::new();
    for line in code.lines() {
        let t = line.trim();
        let starts_use = t.starts_with("use ")
            || (t.starts_with("pub") && t.split_whitespace().nth(1) == Some("use"));
        if statement.is_empty() && !starts_use {
            continue;
        }
        statement.push_str(t);
        statement.push(' ');
        if let Some(end) = statement.find(';') {
            let tree = statement[..end].split_once("use ").map_or("", |(_, t)| t);
            paths.extend(expand(tree).into_iter().filter(|p| ours(p)));
            statement.clear();
        }
    }
    let bytes = code.as_bytes();
    let is_path_char = |c: u8| c.is_ascii_alphanumeric() || c == b'_' || c == b':';
    let mut i = 0;
    while i < bytes.len() {
        if is_path_char(bytes[i]) && (i == 0 || !is_path_char(bytes[i - 1])) {
            let start = i;
            while i < bytes.len() && is_path_char(bytes[i]) {
                i += 1;
            }
            let path = code[start..i].trim_end_matches(':');
            if path.contains("::") && ours(path) {
                paths.insert(path.to_string());
            }
        } else {
            i += 1;
        }
    }
    paths
}

/// The paths of one use tree: `crate::{a, b::{c, self}}` is `crate::a`, `crate::b::c` and
/// `crate::b`; renames (`as`) and globs (`*`) name their path.
fn expand(tree: &str) -> Vec<String> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        let path = tree.split(" as ").next().unwrap_or_default().trim();
        return vec![path.trim_end_matches("::*").to_string()];
    };
    let prefix = tree[..open].trim().trim_end_matches("::");
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let (mut parts, mut depth, mut start) = (Vec::new(), 0, 0);
    for (i, c) in inner.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&inner[start..]);
    parts
        .into_iter()
        .filter(|p| !p.trim().is_empty())
        .flat_map(expand)
        .map(|p| match p.as_str() {
            "self" => prefix.to_string(),
            _ if prefix.is_empty() => p,
            _ => format!("{prefix}::{p}"),
        })
        .collect()
}

/// The file a path names, from the file `file` (module path `here`): the longest prefix of
/// the path that is a file of the tree.
fn resolve(tree: &Tree, here: &[String], file: &str, path: &str) -> Option<String> {
    let mut segments: Vec<&str> = path.split("::").collect();
    let mut base: Vec<String> = match segments.first() {
        Some(&"crate") => {
            segments.remove(0);
            Vec::new()
        }
        Some(&"super") => {
            let mut base = here.to_vec();
            while segments.first() == Some(&"super") {
                segments.remove(0);
                base.pop();
            }
            base
        }
        _ => here.to_vec(),
    };
    let root = if file == "main.rs" {
        "main.rs"
    } else {
        "lib.rs"
    };
    let mut found = Some(if base.is_empty() {
        root.to_string()
    } else {
        file_of(tree, &base)?
    });
    for segment in segments {
        base.push(segment.to_string());
        match file_of(tree, &base) {
            Some(f) => found = Some(f),
            None => break,
        }
    }
    found
}

/// The file of a module path, if the tree has one.
fn file_of(tree: &Tree, module: &[String]) -> Option<String> {
    let stem = module.join("/");
    [format!("{stem}.rs"), format!("{stem}/mod.rs")]
        .into_iter()
        .find(|f| tree.contains_key(f))
}
