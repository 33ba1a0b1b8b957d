//! The source's shape, checked cheaply (it reads `src/`, it builds nothing, pure std):
//! - no file under `src/` has more than [`MAX_LINES`] lines, tests aside (`tests.rs`,
//!   `*_tests.rs` and a trailing `#[cfg(test)]` module do not count);
//! - no two sibling modules import each other, directly or round a longer loop (a module
//!   and its own children do not count: `mod.rs` re-exports and `super::` from a child are
//!   how a module is put together);
//! - a method is named only where it plugs in.
//!
//! The import check reads paths, not names in scope: `use` trees and `crate::`/`super::`/
//! `self::` paths in code, resolved against the module tree that the `mod` declarations
//! (with their `#[path]`s) build from each crate root. Test-only items (`#[cfg(test)]`) are
//! left out, as they are from the line count.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fs;
use std::path::{Path, PathBuf};

/// The most lines a source file may have, tests aside.
const MAX_LINES: usize = 1200;

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", dir.display()))
        .map(|e| e.expect("a directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn read(p: &Path) -> String {
    fs::read_to_string(p).unwrap_or_else(|e| panic!("cannot read {}: {e}", p.display()))
}

fn shown(p: &Path) -> String {
    p.strip_prefix(Path::new(env!("CARGO_MANIFEST_DIR")))
        .unwrap_or(p)
        .display()
        .to_string()
}

fn is_test_file(p: &Path) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name == "tests.rs" || name.ends_with("_tests.rs")
}

// ---------------------------------------------------------------- file length

/// Where a trailing test item starts: a top-level `#[cfg(test)]` (other attributes may
/// follow it) on a `mod`, either `mod x;` or `mod x { ... }` whose closing brace (the
/// first `}` in column 0 after it, as rustfmt lays it out) is the file's last line.
fn trailing_test_item(lines: &[&str]) -> Option<usize> {
    let last = lines.iter().rposition(|l| !l.trim().is_empty())?;
    let start = lines[..=last]
        .iter()
        .rposition(|l| l.trim_end() == "#[cfg(test)]")?;
    let mut i = start + 1;
    while i <= last && lines[i].starts_with("#[") {
        i += 1;
    }
    let decl = lines.get(i)?.trim_end();
    let is_mod = decl.starts_with("mod ")
        || (decl.starts_with("pub") && decl.contains(" mod ") && !decl.contains('('))
        || decl.starts_with("pub(crate) mod ")
        || decl.starts_with("pub(super) mod ");
    if !is_mod {
        return None;
    }
    let end = if decl.ends_with(';') {
        i
    } else if decl.ends_with('{') {
        i + 1
            + lines[i + 1..=last]
                .iter()
                .position(|l| l.starts_with('}'))?
    } else {
        return None;
    };
    (end == last).then_some(start)
}

/// The lines that count: all of them, less trailing test modules and declarations.
fn counted_lines(text: &str) -> usize {
    let mut lines: Vec<&str> = text.lines().collect();
    while let Some(start) = trailing_test_item(&lines) {
        lines.truncate(start);
    }
    while lines.last().is_some_and(|l| l.trim().is_empty()) {
        lines.pop();
    }
    lines.len()
}

#[test]
fn no_source_file_is_over_the_line_limit() {
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    assert!(
        files.len() > 20,
        "found only {} files under src/",
        files.len()
    );
    let long: Vec<String> = files
        .iter()
        .filter(|p| !is_test_file(p))
        .filter_map(|p| {
            let n = counted_lines(&read(p));
            (n > MAX_LINES).then(|| format!("{}: {n} lines", shown(p)))
        })
        .collect();
    assert!(
        long.is_empty(),
        "files over {MAX_LINES} lines (tests aside); split them:\n  {}",
        long.join("\n  ")
    );
}

#[test]
fn trailing_tests_do_not_count() {
    let body = "fn a() {}\n\n#[cfg(test)]\nmod golden_tests;\n#[cfg(test)]\n#[allow(x)]\nmod tests {\n    use super::*;\n}\n";
    assert_eq!(counted_lines(body), 1);
    // A test module that is not last counts: code follows it.
    let mid = "#[cfg(test)]\nmod tests {\n}\n\nfn b() {}\n";
    assert_eq!(counted_lines(mid), 5);
}

// ---------------------------------------------------------------- tokens

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Ident(String),
    /// `::`
    Sep,
    Str(String),
    Punct(char),
}

/// Rust's tokens as far as paths need them: comments dropped, strings and characters
/// kept whole (so that neither a `{` nor a `crate::` inside one counts), lifetimes dropped.
fn tokens(text: &str) -> Vec<(Tok, usize)> {
    let c: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line) = (0, 1);
    let at = |i: usize| c.get(i).copied().unwrap_or('\0');
    while i < c.len() {
        let ch = c[i];
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && at(i + 1) == '/' {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && at(i + 1) == '*' {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && at(i + 1) == '*' {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && at(i + 1) == '/' {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    if c[i] == '\n' {
                        line += 1;
                    }
                    i += 1;
                }
            }
        } else if ch == '"' {
            let (s, next, lines) = quoted(&c, i + 1);
            out.push((Tok::Str(s), line));
            line += lines;
            i = next;
        } else if ch == '\'' {
            if at(i + 1) == '\\' {
                i += 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if at(i + 2) == '\'' {
                i += 3;
            } else {
                // A lifetime or a label: its name is no path.
                i += 1;
                while at(i).is_alphanumeric() || at(i) == '_' {
                    i += 1;
                }
            }
        } else if ch.is_alphabetic() || ch == '_' {
            let start = i;
            while at(i).is_alphanumeric() || at(i) == '_' {
                i += 1;
            }
            let word: String = c[start..i].iter().collect();
            let raw_string = (word == "r" || word == "br") && (at(i) == '"' || at(i) == '#');
            if raw_string && (at(i) == '"' || c[i..].iter().take_while(|&&x| x == '#').count() > 0)
            {
                let hashes = c[i..].iter().take_while(|&&x| x == '#').count();
                if at(i + hashes) == '"' {
                    let body_start = i + hashes + 1;
                    let mut j = body_start;
                    let closes =
                        |j: usize| c[j] == '"' && (1..=hashes).all(|k| c.get(j + k) == Some(&'#'));
                    while j < c.len() && !closes(j) {
                        j += 1;
                    }
                    let s: String = c[body_start..j.min(c.len())].iter().collect();
                    line += s.matches('\n').count();
                    out.push((Tok::Str(s), line));
                    i = (j + 1 + hashes).min(c.len());
                    continue;
                }
                if word == "r" && at(i) == '#' && (at(i + 1).is_alphabetic() || at(i + 1) == '_') {
                    // A raw identifier, r#type.
                    let s = i + 1;
                    i += 1;
                    while at(i).is_alphanumeric() || at(i) == '_' {
                        i += 1;
                    }
                    out.push((Tok::Ident(c[s..i].iter().collect()), line));
                    continue;
                }
            }
            if word == "b" && at(i) == '"' {
                let (s, next, lines) = quoted(&c, i + 1);
                out.push((Tok::Str(s), line));
                line += lines;
                i = next;
                continue;
            }
            if word == "b" && at(i) == '\'' {
                i += if at(i + 1) == '\\' { 4 } else { 3 };
                while i < c.len() && c[i - 1] != '\'' {
                    i += 1;
                }
                continue;
            }
            out.push((Tok::Ident(word), line));
        } else if ch.is_ascii_digit() {
            while at(i).is_alphanumeric()
                || at(i) == '_'
                || at(i) == '.' && at(i + 1).is_ascii_digit()
            {
                i += 1;
            }
        } else if ch == ':' && at(i + 1) == ':' {
            out.push((Tok::Sep, line));
            i += 2;
        } else {
            out.push((Tok::Punct(ch), line));
            i += 1;
        }
    }
    out
}

/// A quoted string's body from `start` (after the quote): (body, index after the closing
/// quote, newlines in it).
fn quoted(c: &[char], start: usize) -> (String, usize, usize) {
    let mut j = start;
    let mut s = String::new();
    while j < c.len() && c[j] != '"' {
        if c[j] == '\\' {
            j += 1;
        }
        if let Some(&x) = c.get(j) {
            s.push(x);
        }
        j += 1;
    }
    let lines = c[start..j.min(c.len())]
        .iter()
        .filter(|&&x| x == '\n')
        .count();
    (s, j + 1, lines)
}

// ---------------------------------------------------------------- module tree and paths

type ModPath = Vec<String>;

/// A path as written, where it was written.
struct Ref {
    from: ModPath,
    segs: Vec<String>,
    file: PathBuf,
    line: usize,
}

/// A `mod name;` found in a file.
struct Decl {
    parent: ModPath,
    name: String,
    path_attr: Option<String>,
}

/// What one file says: its inline modules, its file modules, and its paths.
#[derive(Default)]
struct FileScan {
    inline: Vec<ModPath>,
    decls: Vec<Decl>,
    refs: Vec<Ref>,
}

fn ident(t: Option<&(Tok, usize)>) -> Option<&str> {
    match t {
        Some((Tok::Ident(s), _)) => Some(s),
        _ => None,
    }
}

fn punct(t: Option<&(Tok, usize)>, p: char) -> bool {
    matches!(t, Some((Tok::Punct(x), _)) if *x == p)
}

/// The index after the bracket that closes the one at `i`.
fn after_group(toks: &[(Tok, usize)], mut i: usize) -> usize {
    let mut depth = 0i32;
    while i < toks.len() {
        match toks[i].0 {
            Tok::Punct('(' | '[' | '{') => depth += 1,
            Tok::Punct(')' | ']' | '}') => {
                depth -= 1;
                if depth <= 0 {
                    return i + 1;
                }
            }
            _ => {}
        }
        i += 1;
    }
    i
}

/// The index after the item that starts at `i`: a `use` ends at its `;`, anything else at
/// a `;` outside brackets or at the brace that closes its body.
fn after_item(toks: &[(Tok, usize)], mut i: usize) -> usize {
    let is_use = ident(toks.get(i)) == Some("use")
        || (ident(toks.get(i)) == Some("pub")
            && toks[i..]
                .iter()
                .take(6)
                .any(|t| t.0 == Tok::Ident("use".into())));
    let mut depth = 0i32;
    while i < toks.len() {
        match toks[i].0 {
            Tok::Punct('(' | '[' | '{') => depth += 1,
            Tok::Punct(')' | ']') => depth -= 1,
            Tok::Punct('}') => {
                depth -= 1;
                if depth <= 0 && !is_use {
                    return i + 1;
                }
            }
            Tok::Punct(';') if depth <= 0 => return i + 1,
            _ => {}
        }
        i += 1;
    }
    i
}

/// The paths of a `use` tree from `i` (after `use`): each leaf's full path.
fn use_tree(
    toks: &[(Tok, usize)],
    i: &mut usize,
    mut prefix: Vec<String>,
    out: &mut Vec<Vec<String>>,
) {
    loop {
        match toks.get(*i).map(|t| &t.0) {
            Some(Tok::Ident(s)) if s == "as" => {
                *i += 2;
                break;
            }
            Some(Tok::Ident(s)) => {
                prefix.push(s.clone());
                *i += 1;
                if toks.get(*i).map(|t| &t.0) == Some(&Tok::Sep) {
                    *i += 1;
                } else {
                    if ident(toks.get(*i)) == Some("as") {
                        *i += 2;
                    }
                    break;
                }
            }
            Some(Tok::Sep) => {
                prefix.push("::".into());
                *i += 1;
            }
            Some(Tok::Punct('{')) => {
                *i += 1;
                while *i < toks.len() && !punct(toks.get(*i), '}') {
                    let before = *i;
                    use_tree(toks, i, prefix.clone(), out);
                    if punct(toks.get(*i), ',') {
                        *i += 1;
                    }
                    if *i == before {
                        *i += 1;
                    }
                }
                *i += 1;
                return;
            }
            Some(Tok::Punct('*')) => {
                *i += 1;
                break;
            }
            _ => break,
        }
    }
    out.push(prefix);
}

/// Reads one file that is module `module`: its `mod` declarations, inline modules and
/// paths, leaving out `#[cfg(test)]` items.
fn scan(file: &Path, module: &ModPath) -> FileScan {
    let toks = tokens(&read(file));
    let mut s = FileScan::default();
    // The inline modules open here: (their path, the brace depth inside them).
    let mut stack: Vec<(ModPath, i32)> = Vec::new();
    let mut depth = 0i32;
    let (mut test_only, mut path_attr) = (false, None::<String>);
    let mut i = 0;
    let current =
        |stack: &Vec<(ModPath, i32)>| stack.last().map_or(module.clone(), |t| t.0.clone());
    while i < toks.len() {
        let (t, line) = &toks[i];
        match t {
            Tok::Punct('#') => {
                let inner = punct(toks.get(i + 1), '!');
                let open = if inner { i + 2 } else { i + 1 };
                let end = after_group(&toks, open);
                let body: Vec<&Tok> = toks[open + 1..end.saturating_sub(1)]
                    .iter()
                    .map(|t| &t.0)
                    .collect();
                if !inner {
                    let cfg_test = body.len() == 4
                        && body[0] == &Tok::Ident("cfg".into())
                        && body[2] == &Tok::Ident("test".into());
                    test_only |= cfg_test;
                    if let [Tok::Ident(p), Tok::Punct('='), Tok::Str(v)] = body[..] {
                        if p == "path" {
                            path_attr = Some(v.clone());
                        }
                    }
                }
                i = end;
                continue;
            }
            _ if test_only => {
                i = after_item(&toks, i);
                test_only = false;
                path_attr = None;
                continue;
            }
            Tok::Ident(w) if w == "mod" => {
                if let Some(name) = ident(toks.get(i + 1)) {
                    let here = current(&stack);
                    if punct(toks.get(i + 2), ';') {
                        s.decls.push(Decl {
                            parent: here,
                            name: name.to_string(),
                            path_attr: path_attr.take(),
                        });
                        i += 3;
                        continue;
                    }
                    if punct(toks.get(i + 2), '{') {
                        let mut inner = here;
                        inner.push(name.to_string());
                        s.inline.push(inner.clone());
                        depth += 1;
                        stack.push((inner, depth));
                        path_attr = None;
                        i += 3;
                        continue;
                    }
                }
            }
            Tok::Ident(w) if w == "use" => {
                let mut j = i + 1;
                let mut paths = Vec::new();
                use_tree(&toks, &mut j, Vec::new(), &mut paths);
                for segs in paths {
                    s.refs.push(Ref {
                        from: current(&stack),
                        segs,
                        file: file.to_path_buf(),
                        line: *line,
                    });
                }
                i = j.max(i + 1);
                continue;
            }
            Tok::Ident(w)
                if (w == "crate" || w == "super" || w == "self")
                    && toks.get(i + 1).map(|t| &t.0) == Some(&Tok::Sep)
                    && !matches!(
                        i.checked_sub(1).and_then(|k| toks.get(k)),
                        Some((Tok::Sep, _))
                    ) =>
            {
                let mut segs = vec![w.clone()];
                let mut j = i + 1;
                while toks.get(j).map(|t| &t.0) == Some(&Tok::Sep) {
                    match ident(toks.get(j + 1)) {
                        Some(n) => segs.push(n.to_string()),
                        None => break,
                    }
                    j += 2;
                }
                s.refs.push(Ref {
                    from: current(&stack),
                    segs,
                    file: file.to_path_buf(),
                    line: *line,
                });
                i = j;
                continue;
            }
            Tok::Punct('{') => depth += 1,
            Tok::Punct('}') => {
                if stack.last().is_some_and(|t| t.1 == depth) {
                    stack.pop();
                }
                depth -= 1;
            }
            Tok::Punct(';') => path_attr = None,
            _ => {}
        }
        i += 1;
    }
    s
}

/// One crate's modules and the paths its files write.
struct Crate {
    modules: BTreeSet<ModPath>,
    refs: Vec<Ref>,
}

/// Follows the `mod` declarations from a crate root, as rustc finds the files.
fn crate_from(root: &Path) -> Crate {
    let mut modules = BTreeSet::from([Vec::new()]);
    let mut refs = Vec::new();
    // (file, its module, the directory its children's files are in)
    let mut queue = VecDeque::from([(
        root.to_path_buf(),
        Vec::new(),
        root.parent().unwrap().to_path_buf(),
    )]);
    let mut seen = BTreeSet::new();
    while let Some((file, module, dir)) = queue.pop_front() {
        if !seen.insert((file.clone(), module.clone())) {
            continue;
        }
        let s = scan(&file, &module);
        modules.extend(s.inline);
        refs.extend(s.refs);
        for d in s.decls {
            let mut child = d.parent.clone();
            child.push(d.name.clone());
            // Inline modules between the file's module and the declaration are folders.
            let mut base = dir.clone();
            for seg in &d.parent[module.len()..] {
                base.push(seg);
            }
            let (path, child_dir) = match &d.path_attr {
                Some(p) => {
                    let f = file.parent().unwrap().join(p);
                    let cd = f.with_extension("");
                    (f, cd)
                }
                None => {
                    let flat = base.join(format!("{}.rs", d.name));
                    if flat.exists() {
                        (flat, base.join(&d.name))
                    } else {
                        (base.join(&d.name).join("mod.rs"), base.join(&d.name))
                    }
                }
            };
            assert!(
                path.exists(),
                "{} declares `mod {}` but {} is missing",
                shown(&file),
                d.name,
                shown(&path)
            );
            let child_dir = if path.file_name().is_some_and(|n| n == "mod.rs") {
                path.parent().unwrap().to_path_buf()
            } else {
                child_dir
            };
            modules.insert(child.clone());
            queue.push_back((path, child, child_dir));
        }
    }
    Crate { modules, refs }
}

/// The module a path reaches: the longest known module its segments name (None for
/// another crate's path or a name in scope that is no module).
fn resolve(krate: &Crate, from: &ModPath, segs: &[String]) -> Option<ModPath> {
    let mut base: ModPath;
    let mut rest = segs;
    match segs.first().map(String::as_str) {
        Some("crate") => {
            base = Vec::new();
            rest = &segs[1..];
        }
        Some("self") => {
            base = from.clone();
            rest = &segs[1..];
        }
        Some("super") => {
            base = from.clone();
            while rest.first().map(String::as_str) == Some("super") {
                base.pop()?;
                rest = &rest[1..];
            }
        }
        Some(name) if name != "::" => {
            let mut child = from.clone();
            child.push(name.to_string());
            if !krate.modules.contains(&child) {
                return None;
            }
            base = child;
            rest = &segs[1..];
        }
        _ => return None,
    }
    for seg in rest {
        if seg == "self" {
            continue;
        }
        let mut next = base.clone();
        next.push(seg.clone());
        if !krate.modules.contains(&next) {
            break;
        }
        base = next;
    }
    Some(base)
}

fn name(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        format!("crate::{}", m.join("::"))
    }
}

/// The cycles between siblings: for each set of sibling modules that reach each other
/// through their imports, the imports that close the loop.
fn sibling_cycles(krate: &Crate) -> Vec<String> {
    // sibling -> sibling, with one place each edge is written.
    let mut edges: BTreeMap<ModPath, BTreeMap<ModPath, String>> = BTreeMap::new();
    for r in &krate.refs {
        let Some(to) = resolve(krate, &r.from, &r.segs) else {
            continue;
        };
        let common = r.from.iter().zip(&to).take_while(|(a, b)| a == b).count();
        if common == r.from.len() || common == to.len() {
            continue; // a module and its own ancestor or descendant
        }
        let (a, b) = (r.from[..=common].to_vec(), to[..=common].to_vec());
        edges
            .entry(a)
            .or_default()
            .entry(b)
            .or_insert_with(|| format!("{}:{} `{}`", shown(&r.file), r.line, r.segs.join("::")));
    }
    let reach = |start: &ModPath| {
        let mut seen = BTreeSet::new();
        let mut queue = VecDeque::from([start.clone()]);
        while let Some(m) = queue.pop_front() {
            for next in edges.get(&m).into_iter().flat_map(|e| e.keys()) {
                if seen.insert(next.clone()) {
                    queue.push_back(next.clone());
                }
            }
        }
        seen
    };
    let mut found = Vec::new();
    let mut done = BTreeSet::new();
    for a in edges.keys() {
        if done.contains(a) {
            continue;
        }
        let from_a = reach(a);
        if !from_a.contains(a) {
            continue;
        }
        let group: Vec<ModPath> = from_a
            .iter()
            .filter(|b| reach(b).contains(a))
            .cloned()
            .collect();
        let mut lines = Vec::new();
        for x in &group {
            for (y, at) in &edges[x] {
                if group.contains(y) {
                    lines.push(format!("{} -> {}: {at}", name(x), name(y)));
                }
            }
        }
        done.extend(group);
        found.push(lines.join("\n    "));
    }
    found
}

#[test]
fn no_sibling_modules_import_each_other() {
    let mut cycles = Vec::new();
    for root in ["lib.rs", "main.rs"] {
        let root = src().join(root);
        if root.exists() {
            let krate = crate_from(&root);
            assert!(
                krate.modules.len() > 1,
                "{} declares no modules",
                shown(&root)
            );
            cycles.extend(sibling_cycles(&krate));
        }
    }
    assert!(
        cycles.is_empty(),
        "sibling modules that import each other (move what both need into one of them, or below their parent):\n  {}",
        cycles.join("\n  ")
    );
}

#[test]
fn paths_resolve_and_cycles_are_found() {
    let krate = Crate {
        modules: [
            vec![],
            vec!["a"],
            vec!["a", "x"],
            vec!["b"],
            vec!["b", "y"],
            vec!["c"],
        ]
        .into_iter()
        .map(|m| m.into_iter().map(String::from).collect())
        .collect(),
        refs: Vec::new(),
    };
    let m = |s: &str| -> ModPath {
        s.split("::")
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect()
    };
    let at = |from: &str, path: &str| Ref {
        from: m(from),
        segs: path.split("::").map(String::from).collect(),
        file: PathBuf::from("f.rs"),
        line: 1,
    };
    assert_eq!(
        resolve(&krate, &m("a::x"), &m("super::super::b::y::Thing")),
        Some(m("b::y"))
    );
    assert_eq!(resolve(&krate, &m("a"), &m("x::f")), Some(m("a::x")));
    assert_eq!(resolve(&krate, &m("a"), &m("serde::Serialize")), None);
    let mut k = krate;
    // a's child reaches b's child and back: a <-> b; a and its child do not count.
    k.refs = vec![
        at("a::x", "crate::b::y::f"),
        at("b::y", "crate::a::x::g"),
        at("a", "self::x::h"),
        at("a::x", "super::h"),
        at("c", "crate::a::x"),
    ];
    let cycles = sibling_cycles(&k);
    assert_eq!(cycles.len(), 1, "{cycles:?}");
    assert!(
        cycles[0].contains("crate::a -> crate::b") && cycles[0].contains("crate::b -> crate::a")
    );
    let toks = tokens("let s = \"crate::a::b {\"; // crate::c\n'{'; r#\"crate::d\"#; x::<'a>");
    assert!(
        !toks.iter().any(|t| t.0 == Tok::Ident("crate".into())),
        "{toks:?}"
    );
}

// ---------------------------------------------------------------- the method seam

/// Where a one-shot method may be named: inside `infer` (the seam and the methods), the
/// enum itself, the card, and the `--method` flag.
const METHOD_NAMED_IN: &[&str] = &[
    "src/infer/",
    "src/model/preset.rs",
    "src/modelfile.rs",
    "src/cli/train.rs",
];

// `grep -rnE "Method::(Paper|Compare|Match)" src/` with the allowed places left out
// (axum's `Method::POST` does not match).
#[test]
fn methods_are_named_only_where_they_plug_in() {
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let mut hits = Vec::new();
    for p in &files {
        let rel = shown(p);
        if METHOD_NAMED_IN.iter().any(|a| rel.starts_with(a)) {
            continue;
        }
        for (n, line) in read(p).lines().enumerate() {
            let named = ["Paper", "Compare", "Match"]
                .iter()
                .any(|m| line.contains(&format!("Method::{m}")));
            if named {
                hits.push(format!("{rel}:{}: {}", n + 1, line.trim()));
            }
        }
    }
    assert!(
        hits.is_empty(),
        "a method is named outside infer, the card and the --method flag:\n  {}",
        hits.join("\n  ")
    );
}
