//! No module cycle in either crate (`hcg-core`'s and `hcg-server`'s `src/`).
//!
//! The rule. A module is a file: `lib.rs`/`main.rs` is the crate root, `foo.rs` and
//! `foo/mod.rs` are `foo`, `foo/bar.rs` is `foo::bar`; inline modules (`mod tests { .. }`) belong
//! to their file. Every path a file writes that starts at `crate::`, `super::` or `self::` (in
//! `use` trees and inline in code) is resolved to the deepest file module it names; a name a
//! module merely imports or re-exports (`pub use x::Y`, or a private `use` a child reaches
//! through `super::Y`) is followed to the module that `use` points at. An edge from module `A` to
//! module `B` is then lifted to the two siblings under their closest common ancestor that contain
//! `A` and `B`: `crate::env::build` using `crate::expert::grasps` is an edge `env -> expert` among
//! the crate root's children, `expert::planner` using `super::waypoints` an edge
//! `planner -> waypoints` among `expert`'s children. Edges between a module and its own ancestor
//! or descendant (a parent using or re-exporting its children, a child using its parent's items)
//! are not dependencies between siblings and are left out. The test fails when, among the
//! children of any module, the edges close a cycle, and names it with one place per edge.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type ModPath = Vec<String>;

/// One path a file writes, made absolute, with its line.
struct Reference {
    path: Vec<String>,
    line: usize,
}

struct UseItem {
    /// Absolute path the `use` points at.
    target: Vec<String>,
    /// The name it binds in the module.
    name: String,
}

struct FileModule {
    file: String,
    refs: Vec<(ModPath, Reference)>,
    uses: Vec<UseItem>,
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    PathSep,
    Open,
    Close,
    Comma,
    Semi,
    Star,
    Other(char),
}

/// Tokens with their line, comments and literals dropped.
fn tokenize(src: &str) -> Vec<(Tok, usize)> {
    let c: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line) = (0, 1);
    while i < c.len() {
        let ch = c[i];
        let next = c.get(i + 1).copied();
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    line += usize::from(c[i] == '\n');
                    i += 1;
                }
            }
        } else if ch == 'r' && (next == Some('"') || next == Some('#')) && raw_string_at(&c, i) {
            // r"..." or r#"..."#
            let mut j = i + 1;
            let mut hashes = 0;
            while c[j] == '#' {
                hashes += 1;
                j += 1;
            }
            j += 1;
            loop {
                if j >= c.len() {
                    break;
                }
                if c[j] == '"' && (0..hashes).all(|h| c.get(j + 1 + h) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                line += usize::from(c[j] == '\n');
                j += 1;
            }
            i = j;
        } else if ch == '"' {
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' {
                    i += 1;
                }
                line += usize::from(c.get(i) == Some(&'\n'));
                i += 1;
            }
            i += 1;
        } else if ch == '\'' {
            // A char literal ('a', '\n', '\u{..}') or a lifetime ('a).
            if next == Some('\\') {
                i += 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
            } else {
                i += 1;
                while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                    i += 1;
                }
            }
        } else if ch.is_alphabetic() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            // b"..." and b'.' are literals, not an identifier `b`.
            let word: String = c[start..i].iter().collect();
            if word == "b" && matches!(c.get(i), Some('"') | Some('\'')) {
                continue;
            }
            out.push((Tok::Ident(word), line));
        } else if ch.is_ascii_digit() {
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_' || c[i] == '.') {
                i += 1;
            }
        } else {
            let tok = match ch {
                ':' if next == Some(':') => {
                    i += 1;
                    Tok::PathSep
                }
                '{' => Tok::Open,
                '}' => Tok::Close,
                ',' => Tok::Comma,
                ';' => Tok::Semi,
                '*' => Tok::Star,
                other => Tok::Other(other),
            };
            out.push((tok, line));
            i += 1;
        }
    }
    out
}

fn raw_string_at(c: &[char], i: usize) -> bool {
    // Not part of an identifier (`for"` cannot occur; `bar#` cannot either), and the hashes
    // end in a quote.
    if i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_') {
        return false;
    }
    let mut j = i + 1;
    while j < c.len() && c[j] == '#' {
        j += 1;
    }
    c.get(j) == Some(&'"')
}

fn ident(t: &Tok) -> Option<&str> {
    match t {
        Tok::Ident(s) => Some(s),
        _ => None,
    }
}

/// Parses a use tree starting at `toks[*i]`, appending (path, bound name) leaves.
fn use_tree(
    toks: &[(Tok, usize)],
    i: &mut usize,
    prefix: &[String],
    out: &mut Vec<(Vec<String>, String)>,
) {
    let mut path = prefix.to_vec();
    loop {
        match toks.get(*i).map(|t| &t.0) {
            Some(Tok::Ident(s)) => {
                path.push(s.clone());
                *i += 1;
                if toks.get(*i).map(|t| &t.0) == Some(&Tok::PathSep) {
                    *i += 1;
                    continue;
                }
                let mut name = path.last().cloned().unwrap_or_default();
                if toks.get(*i).map(|t| &t.0) == Some(&Tok::Ident("as".into())) {
                    name = toks
                        .get(*i + 1)
                        .and_then(|t| ident(&t.0))
                        .unwrap_or("_")
                        .to_string();
                    *i += 2;
                }
                if name == "self" {
                    path.pop();
                    name = path.last().cloned().unwrap_or_default();
                }
                out.push((path, name));
                return;
            }
            Some(Tok::Open) => {
                *i += 1;
                loop {
                    match toks.get(*i).map(|t| &t.0) {
                        Some(Tok::Close) => {
                            *i += 1;
                            return;
                        }
                        Some(Tok::Comma) => *i += 1,
                        None => return,
                        _ => use_tree(toks, i, &path, out),
                    }
                }
            }
            Some(Tok::Star) => {
                *i += 1;
                out.push((path, "*".into()));
                return;
            }
            _ => return,
        }
    }
}

/// The absolute path (from the crate root) a written path names, seen from module `here`
/// (the file's module plus the inline modules around the path); None for other crates.
fn absolute(here: &[String], path: &[String]) -> Option<Vec<String>> {
    let first = path.first()?;
    let mut out: Vec<String>;
    let mut rest = path;
    match first.as_str() {
        "crate" => {
            out = Vec::new();
            rest = &rest[1..];
        }
        "super" | "self" => {
            out = here.to_vec();
            while let Some(seg) = rest.first() {
                match seg.as_str() {
                    "self" => {}
                    "super" => {
                        out.pop()?;
                    }
                    _ => break,
                }
                rest = &rest[1..];
            }
        }
        _ => return None,
    }
    out.extend(rest.iter().cloned());
    Some(out)
}

fn parse_file(file: String, module: &ModPath, src: &str) -> FileModule {
    let toks = tokenize(src);
    let mut refs = Vec::new();
    let mut uses = Vec::new();
    // Inline modules: (name, brace depth at which they close).
    let mut inline: Vec<(String, usize)> = Vec::new();
    let mut depth = 0usize;
    let mut i = 0;
    while i < toks.len() {
        let here: ModPath = module
            .iter()
            .cloned()
            .chain(inline.iter().map(|m| m.0.clone()))
            .collect();
        let (tok, line) = (&toks[i].0, toks[i].1);
        match tok {
            Tok::Open => depth += 1,
            Tok::Close => {
                depth = depth.saturating_sub(1);
                if inline.last().is_some_and(|m| m.1 == depth) {
                    inline.pop();
                }
            }
            Tok::Ident(w) if w == "mod" => {
                if let (Some(name), Some(Tok::Open)) = (
                    toks.get(i + 1).and_then(|t| ident(&t.0)),
                    toks.get(i + 2).map(|t| &t.0),
                ) {
                    inline.push((name.to_string(), depth));
                    depth += 1;
                    i += 3;
                    continue;
                }
            }
            Tok::Ident(w)
                if w == "use" && i.checked_sub(1).is_none_or(|p| toks[p].0 != Tok::PathSep) =>
            {
                i += 1;
                let mut leaves = Vec::new();
                use_tree(&toks, &mut i, &[], &mut leaves);
                for (path, name) in leaves {
                    // A private `use` of an extern crate or a child (2018 paths): relative to here.
                    let abs = absolute(&here, &path).or_else(|| {
                        let mut p = here.clone();
                        p.extend(path.iter().cloned());
                        Some(p)
                    });
                    if let Some(abs) = abs {
                        if inline.is_empty() {
                            uses.push(UseItem {
                                target: abs.clone(),
                                name,
                            });
                        }
                        if absolute(&here, &path).is_some() {
                            refs.push((here.clone(), Reference { path: abs, line }));
                        }
                    }
                }
                continue;
            }
            Tok::Ident(w)
                if (w == "crate" || w == "super" || w == "self")
                    && toks.get(i + 1).map(|t| &t.0) == Some(&Tok::PathSep)
                    && i.checked_sub(1).is_none_or(|p| toks[p].0 != Tok::PathSep) =>
            {
                let mut path = vec![w.clone()];
                let mut j = i + 1;
                while toks.get(j).map(|t| &t.0) == Some(&Tok::PathSep) {
                    match toks.get(j + 1).and_then(|t| ident(&t.0)) {
                        Some(s) => path.push(s.to_string()),
                        None => break,
                    }
                    j += 2;
                }
                if let Some(abs) = absolute(&here, &path) {
                    refs.push((here.clone(), Reference { path: abs, line }));
                }
                i = j;
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    FileModule { file, refs, uses }
}

struct Crate {
    name: String,
    modules: BTreeMap<ModPath, FileModule>,
}

impl Crate {
    fn from_sources(name: &str, files: &[(String, String)]) -> Crate {
        let mut modules = BTreeMap::new();
        for (rel, src) in files {
            let rel = rel.trim_end_matches(".rs");
            let mut parts: Vec<String> = rel.split('/').map(String::from).collect();
            if matches!(
                parts.last().map(String::as_str),
                Some("mod" | "lib" | "main")
            ) {
                parts.pop();
            }
            modules.insert(
                parts.clone(),
                parse_file(format!("{name}/src/{rel}.rs"), &parts, src),
            );
        }
        Crate {
            name: name.into(),
            modules,
        }
    }

    fn from_dir(name: &str, src: &Path) -> Crate {
        let mut files = Vec::new();
        let mut stack = vec![src.to_path_buf()];
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let p: PathBuf = entry.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|e| e == "rs") {
                    let rel = p
                        .strip_prefix(src)
                        .unwrap()
                        .to_string_lossy()
                        .replace('\\', "/");
                    files.push((rel, std::fs::read_to_string(&p).unwrap()));
                }
            }
        }
        assert!(
            files.len() > 3,
            "{name}: found only {} files under {}",
            files.len(),
            src.display()
        );
        Crate::from_sources(name, &files)
    }

    /// The deepest file module a path names, following imports and re-exports of the name after it.
    fn resolve(&self, path: &[String]) -> ModPath {
        let mut path = path.to_vec();
        for _ in 0..16 {
            let module = self.module_of(&path);
            let n = module.len();
            let Some(name) = path.get(n) else {
                return module;
            };
            // A name the module imports or re-exports: follow it to where it comes from.
            let via = self.modules[&module].uses.iter().find(|u| &u.name == name);
            match via {
                Some(u) if name != "*" => {
                    let mut next = u.target.clone();
                    next.extend(path[n + 1..].iter().cloned());
                    if next == path {
                        return module;
                    }
                    path = next;
                }
                _ => return module,
            }
        }
        self.module_of(&path)
    }

    /// The deepest file module a path starts with.
    fn module_of(&self, path: &[String]) -> ModPath {
        let mut n = path.len();
        while n > 0 && !self.modules.contains_key(&path[..n]) {
            n -= 1;
        }
        path[..n].to_vec()
    }

    /// Sibling edges: (parent, from child, to child) -> first place seen.
    fn edges(&self) -> BTreeMap<(ModPath, String, String), String> {
        let mut edges = BTreeMap::new();
        for (module, fm) in &self.modules {
            for (_, r) in &fm.refs {
                let target = self.resolve(&r.path);
                let common = module
                    .iter()
                    .zip(&target)
                    .take_while(|(a, b)| a == b)
                    .count();
                if common == module.len() || common == target.len() {
                    continue; // the same module, an ancestor or a descendant
                }
                edges
                    .entry((
                        module[..common].to_vec(),
                        module[common].clone(),
                        target[common].clone(),
                    ))
                    .or_insert_with(|| {
                        format!("{}:{} uses crate::{}", fm.file, r.line, r.path.join("::"))
                    });
            }
        }
        edges
    }

    /// Every cycle (one per strongly connected component), as readable lines.
    fn cycles(&self) -> Vec<String> {
        let edges = self.edges();
        let mut by_parent: BTreeMap<ModPath, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
        for (parent, from, to) in edges.keys() {
            by_parent
                .entry(parent.clone())
                .or_default()
                .entry(from.clone())
                .or_default()
                .insert(to.clone());
        }
        let mut found = Vec::new();
        for (parent, graph) in &by_parent {
            let mut done: BTreeSet<String> = BTreeSet::new();
            for start in graph.keys() {
                if done.contains(start) {
                    continue;
                }
                if let Some(cycle) = cycle_through(graph, start) {
                    let scope = if parent.is_empty() {
                        format!("{} (crate root)", self.name)
                    } else {
                        format!("{}::{}", self.name, parent.join("::"))
                    };
                    let mut lines = vec![format!(
                        "cycle among the children of {scope}: {}",
                        cycle.join(" -> ")
                    )];
                    for w in cycle.windows(2) {
                        lines.push(format!(
                            "    {} -> {}: {}",
                            w[0],
                            w[1],
                            edges[&(parent.clone(), w[0].clone(), w[1].clone())]
                        ));
                    }
                    done.extend(cycle.iter().cloned());
                    found.push(lines.join("\n"));
                }
            }
        }
        found
    }
}

/// A shortest cycle from `start` back to itself (breadth first), if any.
fn cycle_through(graph: &BTreeMap<String, BTreeSet<String>>, start: &str) -> Option<Vec<String>> {
    let mut prev: BTreeMap<String, String> = BTreeMap::new();
    let mut queue = std::collections::VecDeque::from([start.to_string()]);
    while let Some(node) = queue.pop_front() {
        for next in graph.get(&node).into_iter().flatten() {
            if next == start {
                let mut back = Vec::new();
                let mut at = node.clone();
                while at != start {
                    back.push(at.clone());
                    at = prev[&at].clone();
                }
                back.reverse();
                let mut path = vec![start.to_string()];
                path.extend(back);
                path.push(start.to_string());
                return Some(path);
            }
            if !prev.contains_key(next) && next != start {
                prev.insert(next.clone(), node.clone());
                queue.push_back(next.clone());
            }
        }
    }
    None
}

fn crates() -> Vec<Crate> {
    let core = Path::new(env!("CARGO_MANIFEST_DIR"));
    vec![
        Crate::from_dir("hcg-core", &core.join("src")),
        Crate::from_dir("hcg-server", &core.join("../cli/src")),
    ]
}

#[test]
fn no_module_cycle_in_either_crate() {
    let cycles: Vec<String> = crates().iter().flat_map(Crate::cycles).collect();
    assert!(cycles.is_empty(), "module cycles:\n{}", cycles.join("\n"));
}

/// The scanner itself: it sees sibling cycles through `use`, inline paths, `super::`, braces and
/// re-exports, and leaves parent/child edges alone.
#[test]
fn the_scan_finds_the_cycles_it_should() {
    let files = |list: &[(&str, &str)]| -> Vec<(String, String)> {
        list.iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    };
    let tree = files(&[
        (
            "lib.rs",
            "mod a; mod b; mod c; mod d; pub use d::Dee; fn f() { a::x(); }",
        ),
        (
            "a.rs",
            "use crate::{b::{self, Bee}, c as _};\n// crate::d::x in a comment\nfn x() {}",
        ),
        (
            "b.rs",
            "fn y() -> u8 { let s = \"crate::d\"; crate::a::x(); 0 }",
        ),
        ("c.rs", "use super::Dee;"),
        (
            "d/mod.rs",
            "mod e; mod f; pub use e::Dee; use self::f::Eff;",
        ),
        (
            "d/e.rs",
            "pub struct Dee; use super::Eff; #[cfg(test)] mod tests { use super::super::e::Dee; }",
        ),
        (
            "d/f.rs",
            "pub struct Eff; fn g() { let _ = super::e::Dee; }",
        ),
    ]);
    let krate = Crate::from_sources("t", &tree);
    let mut cycles = krate.cycles();
    cycles.sort();
    assert_eq!(cycles.len(), 2, "{cycles:#?}");
    assert!(
        cycles[0].starts_with("cycle among the children of t (crate root): a -> b -> a"),
        "{}",
        cycles[0]
    );
    assert!(
        cycles[0].contains("t/src/b.rs:1 uses crate::a::x"),
        "{}",
        cycles[0]
    );
    assert!(
        cycles[1].starts_with("cycle among the children of t::d: e -> f -> e"),
        "{}",
        cycles[1]
    );
    let edges = krate.edges();
    // c reaches d through the root's re-export; the comment and the string make no edge.
    assert!(edges.contains_key(&(vec![], "c".into(), "d".into())));
    assert!(!edges.contains_key(&(vec![], "a".into(), "d".into())));
    assert!(!edges.contains_key(&(vec![], "b".into(), "d".into())));
}
