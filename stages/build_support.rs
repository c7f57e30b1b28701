// What build.rs computes about the stages' sources and the build, kept in one file that
// build.rs includes and the fingerprint tests include too, so the tests check the very
// functions that made the fingerprints. It sits outside src/: it is not a stage's code.
//
// - `tokens`: a source file as its token stream, without comments (doc comments too),
//   whitespace or `#[cfg(test)] mod ... { }` blocks, so that editing a comment or a
//   unit test leaves every key as it was;
// - `imports`: the source files a file refers to (`crate::`, `super::`, `self::` paths,
//   `use` trees with braces, `mod x;` children), from which a stage's source set is the
//   closure of its module;
// - `build_identity`: the resolved versions and checksums of the crates `stages` links
//   (from Cargo.lock) and the compiler's `rustc -vV`.

#[allow(dead_code)]
mod build_support {
    use std::collections::{BTreeMap, BTreeSet};

    #[derive(Debug, Clone, PartialEq)]
    pub enum Tok {
        /// An identifier, keyword or number.
        Word(String),
        /// A string, byte-string or char literal, verbatim.
        Lit(String),
        /// A punctuation character; `spaced` when whitespace or a comment came before it
        /// (so `& &x` and `&&x` stay apart).
        Punct { c: char, spaced: bool },
        /// A lifetime or label (`'a`).
        Lifetime(String),
    }

    /// Whether two punctuation marks written together form one operator (`&&`, `::`,
    /// `->`, `>>=` ...).
    fn joinable(a: char, b: char) -> bool {
        matches!(
            (a, b),
            ('&', '&')
                | ('|', '|')
                | ('=', '=')
                | ('!', '=')
                | ('<', '=')
                | ('>', '=')
                | ('<', '<')
                | ('>', '>')
                | ('+', '=')
                | ('-', '=')
                | ('*', '=')
                | ('/', '=')
                | ('%', '=')
                | ('^', '=')
                | ('&', '=')
                | ('|', '=')
                | ('.', '.')
                | ('.', '=')
                | (':', ':')
                | ('-', '>')
                | ('=', '>')
                | ('<', '-')
        )
    }

    fn is_word(c: char) -> bool {
        c.is_alphanumeric() || c == '_'
    }

    /// The tokens of Rust source text. Not a full lexer, but exact about what matters
    /// here: comments (line, nested block, doc) are dropped, literals are kept whole so
    /// that nothing inside them is taken for a comment or a path.
    pub fn lex(text: &str) -> Vec<Tok> {
        let s: Vec<char> = text.chars().collect();
        let mut out = Vec::new();
        let mut i = 0;
        let mut spaced = true;
        while i < s.len() {
            let c = s[i];
            if c.is_whitespace() {
                spaced = true;
                i += 1;
                continue;
            }
            if c == '/' && s.get(i + 1) == Some(&'/') {
                while i < s.len() && s[i] != '\n' {
                    i += 1;
                }
                spaced = true;
                continue;
            }
            if c == '/' && s.get(i + 1) == Some(&'*') {
                let mut depth = 0;
                while i < s.len() {
                    if s[i] == '/' && s.get(i + 1) == Some(&'*') {
                        depth += 1;
                        i += 2;
                    } else if s[i] == '*' && s.get(i + 1) == Some(&'/') {
                        depth -= 1;
                        i += 2;
                        if depth == 0 {
                            break;
                        }
                    } else {
                        i += 1;
                    }
                }
                spaced = true;
                continue;
            }
            // raw strings: r"..", r#".."#, br".."
            let raw_start = if c == 'r' {
                Some(i + 1)
            } else if c == 'b' && s.get(i + 1) == Some(&'r') {
                Some(i + 2)
            } else {
                None
            };
            if let Some(mut j) = raw_start {
                let mut hashes = 0;
                while s.get(j) == Some(&'#') {
                    hashes += 1;
                    j += 1;
                }
                if s.get(j) == Some(&'"') {
                    j += 1;
                    loop {
                        if j >= s.len() {
                            break;
                        }
                        if s[j] == '"' && (0..hashes).all(|k| s.get(j + 1 + k) == Some(&'#')) {
                            j += 1 + hashes;
                            break;
                        }
                        j += 1;
                    }
                    out.push(Tok::Lit(s[i..j.min(s.len())].iter().collect()));
                    i = j;
                    spaced = false;
                    continue;
                }
            }
            // strings and byte strings
            if c == '"' || (c == 'b' && s.get(i + 1) == Some(&'"')) {
                let mut j = if c == 'b' { i + 2 } else { i + 1 };
                while j < s.len() && s[j] != '"' {
                    j += if s[j] == '\\' { 2 } else { 1 };
                }
                j = (j + 1).min(s.len());
                out.push(Tok::Lit(s[i..j].iter().collect()));
                i = j;
                spaced = false;
                continue;
            }
            // chars and byte chars against lifetimes
            if c == '\'' || (c == 'b' && s.get(i + 1) == Some(&'\'')) {
                let q = if c == 'b' { i + 1 } else { i };
                let is_char = match s.get(q + 1) {
                    Some('\\') => true,
                    Some(_) => s.get(q + 2) == Some(&'\''),
                    None => false,
                };
                if is_char {
                    let mut j = q + 1;
                    while j < s.len() && s[j] != '\'' {
                        j += if s[j] == '\\' { 2 } else { 1 };
                    }
                    j = (j + 1).min(s.len());
                    out.push(Tok::Lit(s[i..j].iter().collect()));
                    i = j;
                    spaced = false;
                    continue;
                }
                if c == '\'' {
                    let mut j = i + 1;
                    while j < s.len() && is_word(s[j]) {
                        j += 1;
                    }
                    out.push(Tok::Lifetime(s[i + 1..j].iter().collect()));
                    i = j;
                    spaced = false;
                    continue;
                }
            }
            if is_word(c) {
                let mut j = i;
                while j < s.len() && is_word(s[j]) {
                    j += 1;
                }
                out.push(Tok::Word(s[i..j].iter().collect()));
                i = j;
                spaced = false;
                continue;
            }
            // whitespace matters only between two marks that would join into one
            // operator (`& &x` is not `&&x`); anywhere else it is formatting
            let joins = matches!(out.last(), Some(Tok::Punct { c: prev, .. }) if joinable(*prev, c));
            out.push(Tok::Punct { c, spaced: spaced && joins });
            spaced = false;
            i += 1;
        }
        out
    }

    fn is_punct(t: Option<&Tok>, ch: char) -> bool {
        matches!(t, Some(Tok::Punct { c, .. }) if *c == ch)
    }

    fn is_word_tok(t: Option<&Tok>, w: &str) -> bool {
        matches!(t, Some(Tok::Word(x)) if x == w)
    }

    /// The tokens without `#[cfg(test)] mod name { ... }` blocks: unit tests take no part
    /// in what a stage produces.
    pub fn without_test_modules(toks: Vec<Tok>) -> Vec<Tok> {
        let pattern = |t: &[Tok], i: usize| -> bool {
            is_punct(t.get(i), '#')
                && is_punct(t.get(i + 1), '[')
                && is_word_tok(t.get(i + 2), "cfg")
                && is_punct(t.get(i + 3), '(')
                && is_word_tok(t.get(i + 4), "test")
                && is_punct(t.get(i + 5), ')')
                && is_punct(t.get(i + 6), ']')
        };
        let mut out = Vec::with_capacity(toks.len());
        let mut i = 0;
        while i < toks.len() {
            if pattern(&toks, i) {
                let mut j = i + 7;
                if is_word_tok(toks.get(j), "pub") {
                    j += 1;
                    if is_punct(toks.get(j), '(') {
                        while j < toks.len() && !is_punct(toks.get(j), ')') {
                            j += 1;
                        }
                        j += 1;
                    }
                }
                if is_word_tok(toks.get(j), "mod") && matches!(toks.get(j + 1), Some(Tok::Word(_))) && is_punct(toks.get(j + 2), '{') {
                    let mut depth = 0usize;
                    let mut k = j + 2;
                    while k < toks.len() {
                        if is_punct(toks.get(k), '{') {
                            depth += 1;
                        } else if is_punct(toks.get(k), '}') {
                            depth -= 1;
                            if depth == 0 {
                                break;
                            }
                        }
                        k += 1;
                    }
                    i = k + 1;
                    continue;
                }
            }
            out.push(toks[i].clone());
            i += 1;
        }
        out
    }

    /// The tokens without the commas that rustfmt adds or removes as it rewraps a list,
    /// which change no meaning: one before a closing `]`, `}` or `>`, one before `)` in a
    /// group with another comma at its depth (`(a,)` is a tuple, `(a)` is not), and one
    /// after the block of a match arm (after `}` where no closer follows).
    pub fn without_layout_commas(toks: Vec<Tok>) -> Vec<Tok> {
        // per open delimiter: whether a comma has been seen at its depth
        let mut groups: Vec<bool> = Vec::new();
        let mut out: Vec<Tok> = Vec::with_capacity(toks.len());
        for (i, t) in toks.iter().enumerate() {
            match t {
                Tok::Punct { c: '(' | '[' | '{', .. } => groups.push(false),
                Tok::Punct { c: ')' | ']' | '}', .. } => {
                    groups.pop();
                }
                Tok::Punct { c: ',', .. } => {
                    let drop = match toks.get(i + 1) {
                        Some(Tok::Punct { c: ')', .. }) => groups.last().copied().unwrap_or(false),
                        Some(Tok::Punct { c: ']' | '}' | '>', .. }) => true,
                        _ => is_punct(out.last(), '}'),
                    };
                    if let Some(seen) = groups.last_mut() {
                        *seen = true;
                    }
                    if drop {
                        continue;
                    }
                }
                _ => {}
            }
            out.push(t.clone());
        }
        out
    }

    /// The canonical text of a token stream: what the fingerprint hashes.
    pub fn canonical(toks: &[Tok]) -> String {
        let mut out = String::new();
        for t in toks {
            match t {
                Tok::Word(w) => {
                    out.push('\u{1f}');
                    out.push_str(w);
                }
                Tok::Lit(l) => {
                    out.push('\u{1f}');
                    out.push_str(l);
                }
                Tok::Lifetime(l) => {
                    out.push('\u{1f}');
                    out.push('\'');
                    out.push_str(l);
                }
                Tok::Punct { c, spaced } => {
                    out.push(if *spaced { '\u{1e}' } else { '\u{1d}' });
                    out.push(*c);
                }
            }
        }
        out
    }

    /// Blake3 (hex) of a source file's code: its tokens, without comments, formatting
    /// (layout commas too) or test modules.
    pub fn code_hash(text: &str) -> String {
        let toks = without_layout_commas(without_test_modules(lex(text)));
        blake3::hash(canonical(&toks).as_bytes()).to_hex().to_string()
    }

    /// The module path of a file relative to src (`models/vehicle.rs` -> [models,
    /// vehicle]; `lib.rs` -> []; `a/mod.rs` -> [a]).
    fn module_path(file: &str) -> Vec<String> {
        let stem = file.strip_suffix(".rs").unwrap_or(file);
        let mut parts: Vec<String> = stem.split('/').map(str::to_owned).collect();
        if parts.last().is_some_and(|p| p == "mod") || stem == "lib" {
            parts.pop();
        }
        parts
    }

    /// The file a module path's longest prefix names, if any.
    fn resolve(path: &[String], files: &BTreeSet<String>) -> Option<String> {
        for n in (1..=path.len()).rev() {
            let base = path[..n].join("/");
            for candidate in [format!("{base}.rs"), format!("{base}/mod.rs")] {
                if files.contains(&candidate) {
                    return Some(candidate);
                }
            }
        }
        None
    }

    /// Paths of a `use` tree or expression path starting at `i` (just after `prefix::`),
    /// each as its segments.
    fn paths(toks: &[Tok], mut i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
        let mut path = prefix;
        loop {
            match toks.get(i) {
                Some(Tok::Word(w)) => {
                    path.push(w.clone());
                    i += 1;
                    if is_punct(toks.get(i), ':') && is_punct(toks.get(i + 1), ':') {
                        i += 2;
                        continue;
                    }
                    out.push(path);
                    return i;
                }
                Some(Tok::Punct { c: '{', .. }) => {
                    i += 1;
                    loop {
                        if is_punct(toks.get(i), '}') || i >= toks.len() {
                            out.push(path);
                            return i + 1;
                        }
                        i = paths(toks, i, path.clone(), out);
                        // `x as y`, then `,`
                        while i < toks.len() && !is_punct(toks.get(i), ',') && !is_punct(toks.get(i), '}') {
                            i += 1;
                        }
                        if is_punct(toks.get(i), ',') {
                            i += 1;
                        }
                    }
                }
                _ => {
                    out.push(path);
                    return i;
                }
            }
        }
    }

    /// The source files (relative to src) that `file` refers to, itself excluded.
    pub fn imports(file: &str, text: &str, files: &BTreeSet<String>) -> BTreeSet<String> {
        let toks = without_test_modules(lex(text));
        let here = module_path(file);
        let mut found: Vec<Vec<String>> = Vec::new();
        let mut i = 0;
        while i < toks.len() {
            let path_start = |k: usize| is_punct(toks.get(k + 1), ':') && is_punct(toks.get(k + 2), ':');
            match toks.get(i) {
                Some(Tok::Word(w)) if w == "crate" && path_start(i) => {
                    // not the tail of a longer path (`$crate::` in a macro is a Punct first)
                    i = paths(&toks, i + 3, Vec::new(), &mut found);
                    continue;
                }
                Some(Tok::Word(w)) if (w == "super" || w == "self") && path_start(i) && !is_punct(toks.get(i.wrapping_sub(1)), ':') => {
                    let mut base = here.clone();
                    let mut k = i;
                    while is_word_tok(toks.get(k), "super") && path_start(k) {
                        base.pop();
                        k += 3;
                    }
                    if is_word_tok(toks.get(k), "self") && path_start(k) {
                        k += 3;
                    }
                    i = paths(&toks, k, base, &mut found);
                    continue;
                }
                // `mod child;`: the child module is part of this one (not for the crate root,
                // whose children are every module)
                Some(Tok::Word(w)) if w == "mod" && file != "lib.rs" => {
                    if let (Some(Tok::Word(name)), true) = (toks.get(i + 1), is_punct(toks.get(i + 2), ';')) {
                        let mut p = here.clone();
                        p.push(name.clone());
                        found.push(p);
                    }
                }
                _ => {}
            }
            i += 1;
        }
        let mut out: BTreeSet<String> = found.iter().filter_map(|p| resolve(p, files)).collect();
        out.remove(file);
        out
    }

    /// Every file reachable from `module` through `direct` (module first, then sorted).
    pub fn closure(module: &str, direct: &BTreeMap<String, BTreeSet<String>>) -> Vec<String> {
        let mut seen = BTreeSet::new();
        let mut todo = vec![module.to_owned()];
        while let Some(f) = todo.pop() {
            if seen.insert(f.clone()) {
                if let Some(deps) = direct.get(&f) {
                    todo.extend(deps.iter().cloned());
                }
            }
        }
        seen.remove(module);
        std::iter::once(module.to_owned()).chain(seen).collect()
    }

    /// One package of Cargo.lock.
    #[derive(Debug, Clone)]
    struct Package {
        name: String,
        version: String,
        checksum: String,
        source: String,
        dependencies: Vec<String>,
    }

    fn packages(cargo_lock: &str) -> Vec<Package> {
        let mut out = Vec::new();
        let mut current: Option<Package> = None;
        let mut in_deps = false;
        for line in cargo_lock.lines() {
            let line = line.trim();
            if line == "[[package]]" {
                out.extend(current.take());
                current = Some(Package {
                    name: String::new(),
                    version: String::new(),
                    checksum: String::new(),
                    source: String::new(),
                    dependencies: Vec::new(),
                });
                in_deps = false;
                continue;
            }
            let Some(p) = current.as_mut() else { continue };
            let value = |l: &str| l.split_once('=').map(|(_, v)| v.trim().trim_matches('"').to_owned()).unwrap_or_default();
            if in_deps {
                if line.starts_with(']') {
                    in_deps = false;
                } else {
                    p.dependencies.push(line.trim_end_matches(',').trim_matches('"').to_owned());
                }
                continue;
            }
            if line.starts_with("name =") {
                p.name = value(line);
            } else if line.starts_with("version =") {
                p.version = value(line);
            } else if line.starts_with("checksum =") {
                p.checksum = value(line);
            } else if line.starts_with("source =") {
                p.source = value(line);
            } else if line.starts_with("dependencies = [") {
                let rest = line.trim_start_matches("dependencies = [");
                if let Some(inline) = rest.strip_suffix(']') {
                    p.dependencies
                        .extend(inline.split(',').map(|d| d.trim().trim_matches('"').to_owned()).filter(|d| !d.is_empty()));
                } else {
                    in_deps = true;
                }
            }
        }
        out.extend(current);
        out
    }

    /// The crates `root` links, as `name version checksum` lines sorted, from Cargo.lock:
    /// the closure of its dependencies (a dependency names a package by name, or by
    /// `name version` where several versions are locked).
    pub fn linked_crates(cargo_lock: &str, root: &str) -> Vec<String> {
        let all = packages(cargo_lock);
        let find = |dep: &str| -> Option<usize> {
            let mut words = dep.split_whitespace();
            let name = words.next()?;
            let version = words.next();
            all.iter().position(|p| p.name == name && version.is_none_or(|v| p.version == v))
        };
        let Some(start) = all.iter().position(|p| p.name == root && p.source.is_empty()) else {
            return Vec::new();
        };
        let mut seen = BTreeSet::new();
        let mut todo = vec![start];
        while let Some(i) = todo.pop() {
            if seen.insert(i) {
                todo.extend(all[i].dependencies.iter().filter_map(|d| find(d)));
            }
        }
        let mut lines: Vec<String> = seen
            .into_iter()
            .filter(|&i| i != start)
            .map(|i| {
                let p = &all[i];
                let checksum = if p.checksum.is_empty() { "local" } else { &p.checksum };
                format!("{} {} {checksum}", p.name, p.version)
            })
            .collect();
        lines.sort();
        lines
    }

    /// Blake3 (hex) of what built the stages: the crates they link and the compiler.
    pub fn build_identity(crates: &[String], rustc_version: &str, target: &str) -> String {
        let mut h = blake3::Hasher::new();
        h.update(b"wheelrail-build-v1\0");
        for c in crates {
            h.update(c.as_bytes());
            h.update(b"\n");
        }
        h.update(b"rustc\0");
        h.update(rustc_version.trim().as_bytes());
        h.update(b"\0target\0");
        h.update(target.as_bytes());
        h.finalize().to_hex().to_string()
    }
}
