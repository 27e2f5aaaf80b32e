#!/usr/bin/env python3
"""Reports dependency cycles between the modules of every crate under crates/*/src.

For each crate, and inside each module that has submodules, the nodes are the child
modules: a file `foo.rs` or a folder `foo/` under the parent's folder is the module `foo`;
the parent's own file (lib.rs, main.rs, mod.rs, or `foo.rs` beside `foo/`) is not a node.
An edge A -> B means code somewhere inside A names a path into B: `use crate::b::..`,
`crate::b::..`, a `super::..` or `self::..` path that resolves into B, or `crate::Name` where
the parent's file imports or re-exports `Name` from B. Comments and strings are ignored, so
a doc link is not a dependency.

Every strongly connected group of more than one module is printed with the references that
make it; the exit status is 1 if there is any. `--layers` also prints, per crate, the
top-level modules in layers: each module sits on (uses) only modules in lower layers.

Usage: scripts/module_cycles.py [--layers] [--top-level] [crates-dir]
       scripts/module_cycles.py --self-test   (checks the scanner on small made-up crates)
"""

import os
import re
import sys
from collections import defaultdict

# ---------------------------------------------------------------------------------------
# Source text: comments, strings and char literals blanked (newlines kept for line numbers)


def strip_code(text):
    out = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out.append(" " * (j - i))
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif (m := re.compile(r'b?r(#*)"').match(text, i)) and not _ident_before(text, i):
            end = text.find('"' + m.group(1), m.end())
            j = n if end < 0 else end + 1 + len(m.group(1))
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == '"' or (c == "b" and text.startswith('b"', i) and not _ident_before(text, i)):
            j = i + (2 if c == "b" else 1)
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            j += 1
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == "'":
            m = re.compile(r"'(\\(x[0-9a-fA-F]{2}|u\{[0-9a-fA-F]+\}|.)|[^\\'])'").match(text, i)
            if m:
                out.append(" " * (m.end() - i))
                i = m.end()
            else:  # a lifetime or a label
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def _ident_before(text, i):
    return i > 0 and (text[i - 1].isalnum() or text[i - 1] == "_")


TOKEN = re.compile(r"\$?[A-Za-z_][A-Za-z0-9_]*|::|[{}();,*\[\]#!]|\S")


def tokens(code):
    line = 1
    pos = 0
    for m in TOKEN.finditer(code):
        line += code.count("\n", pos, m.start())
        pos = m.start()
        yield m.group(0), line


# ---------------------------------------------------------------------------------------
# Use trees


def parse_use_tree(toks, i):
    """Parses a use tree at toks[i]; returns (list of (segments, alias), next index).

    An alias of "*" marks a glob; None means the last segment is the name brought in."""
    prefix = []
    while i < len(toks):
        t = toks[i][0]
        if t == "::":
            i += 1
        elif t == "{":
            i += 1
            result = []
            while i < len(toks) and toks[i][0] != "}":
                if toks[i][0] == ",":
                    i += 1
                    continue
                sub, i = parse_use_tree(toks, i)
                result += [(prefix + s, a) for s, a in sub]
            return result, i + 1
        elif t == "*":
            return [(prefix, "*")], i + 1
        elif re.match(r"[A-Za-z_]", t):
            prefix.append(t)
            i += 1
            if i + 1 < len(toks) and toks[i][0] == "as":
                return [(prefix, toks[i + 1][0])], i + 2
            if i < len(toks) and toks[i][0] != "::":
                return [(prefix, None)], i
        else:
            return [(prefix, None)], i
    return [(prefix, None)], i


# ---------------------------------------------------------------------------------------
# One file: module path per token, the paths it names, the names its module imports


class FileScan:
    def __init__(self, path, module):
        self.path = path
        self.module = module  # file-system module path, e.g. ["graph_head", "fused"]
        self.refs = []  # (absolute path segments, line, written path)
        self.imports = []  # (scope module path, segments resolved, alias or None or "*")
        self.children = set()  # inline `mod x { .. }` and `mod x;` declared at file level
        self.items = set()  # names of items declared at file level


def resolve(segs, scope, child_names):
    """Absolute segments for a path written in module `scope`, or None if external."""
    if not segs:
        return None
    head = segs[0]
    if head == "crate":
        return segs[1:]
    if head == "self":
        return scope + segs[1:]
    if head == "super":
        up = 0
        while up < len(segs) and segs[up] == "super":
            up += 1
        if up > len(scope):
            return None
        return scope[: len(scope) - up] + segs[up:]
    if head in child_names(scope):
        return scope + segs
    return None


ITEM_KEYWORDS = {"fn", "struct", "enum", "trait", "type", "const", "static", "union", "mod"}


def scan_file(path, module, child_names):
    with open(path, encoding="utf-8") as f:
        code = strip_code(f.read())
    toks = list(tokens(code))
    scan = FileScan(path, module)
    scopes = [(list(module), 0)]  # (module path, brace depth at which it closes)
    depth = 0
    i = 0
    while i < len(toks):
        t, line = toks[i]
        scope = scopes[-1][0]
        if t == "{":
            depth += 1
        elif t == "}":
            depth -= 1
            if len(scopes) > 1 and depth == scopes[-1][1]:
                scopes.pop()
        elif t == "mod" and i + 2 < len(toks) and toks[i + 2][0] in "{;":
            name = toks[i + 1][0]
            if len(scopes) == 1:
                scan.children.add(name)
            if toks[i + 2][0] == "{":
                scopes.append((scope + [name], depth))
                depth += 1
                i += 3
                continue
        elif t in ITEM_KEYWORDS and len(scopes) == 1 and depth == 0 and i + 1 < len(toks):
            scan.items.add(toks[i + 1][0])
        elif t == "macro_rules" and len(scopes) == 1 and i + 2 < len(toks):
            scan.items.add(toks[i + 2][0])
        elif t == "use":
            tree, j = parse_use_tree(toks, i + 1)
            for segs, alias in tree:
                if segs and segs[-1] == "self":
                    segs = segs[:-1]
                written = "::".join(segs)
                absolute = resolve(segs, scope, child_names)
                if absolute is None:
                    continue
                scan.refs.append((absolute, line, written))
                scan.imports.append((scope, absolute, alias))
            i = j
            continue
        elif t == "in" and i >= 2 and toks[i - 1][0] == "(" and toks[i - 2][0] == "pub":
            # `pub(in crate::x)` names a visibility, not a dependency
            while i < len(toks) and toks[i][0] != ")":
                i += 1
            continue
        elif t in ("crate", "super", "self") and i + 1 < len(toks) and toks[i + 1][0] == "::":
            segs, j = [t], i + 1
            while j + 1 < len(toks) and toks[j][0] == "::" and re.match(r"[A-Za-z_]", toks[j + 1][0]):
                segs.append(toks[j + 1][0])
                j += 2
            absolute = resolve(segs, scope, child_names)
            if absolute is not None:
                scan.refs.append((absolute, line, "::".join(segs)))
            i = j
            continue
        i += 1
    return scan


# ---------------------------------------------------------------------------------------
# One crate


def module_files(src):
    """(module path, file) for every .rs file under src; lib.rs/main.rs are the root."""
    found = []
    for dirpath, _, files in os.walk(src):
        rel = os.path.relpath(dirpath, src)
        base = [] if rel == "." else rel.split(os.sep)
        for name in sorted(files):
            if not name.endswith(".rs"):
                continue
            stem = name[:-3]
            if not base and stem in ("lib", "main"):
                found.append(([], os.path.join(dirpath, name)))
            elif stem == "mod":
                found.append((base, os.path.join(dirpath, name)))
            else:
                found.append((base + [stem], os.path.join(dirpath, name)))
    return found


class Crate:
    def __init__(self, name, src):
        self.name = name
        self.src = src
        files = module_files(src)
        self.fs_modules = {tuple(m) for m, _ in files}
        # Nodes are file-system modules; a parent's children are those one level below it.
        self.fs_children = defaultdict(set)
        for m in self.fs_modules:
            for k in range(len(m)):
                self.fs_children[tuple(m[:k])].add(m[k])
        inline = defaultdict(set)
        self.scans = []
        # First pass for inline module names, so relative `use` paths resolve against them.
        for module, path in files:
            pre = scan_file(path, module, lambda scope: self.fs_children[tuple(scope)])
            inline[tuple(module)] |= pre.children
        names = lambda scope: self.fs_children[tuple(scope)] | inline[tuple(scope)]
        for module, path in files:
            self.scans.append(scan_file(path, module, names))
        self.root_scan = {tuple(s.module): s for s in self.scans}
        self.exports = self._exports()

    def _exports(self):
        """Per parent module: a name its own file imports -> the child module it comes from."""
        exports = defaultdict(dict)
        globs = defaultdict(list)
        for scan in self.scans:
            for scope, absolute, alias in scan.imports:
                parent = tuple(scope)
                if parent != tuple(scan.module) or len(absolute) <= len(parent):
                    continue
                if list(absolute[: len(parent)]) != list(parent):
                    continue
                child = absolute[len(parent)]
                if child not in self.fs_children[parent]:
                    continue
                if alias == "*":
                    if len(absolute) == len(parent) + 1:
                        globs[parent].append(child)
                    continue
                name = alias or absolute[-1]
                exports[parent][name] = child
        for parent, children in globs.items():
            for child in children:
                for scan in self.scans:
                    if tuple(scan.module[: len(parent) + 1]) == parent + (child,):
                        for item in scan.items:
                            exports[parent].setdefault(item, child)
        return exports

    def edges(self, parent):
        """Edges between the children of `parent`: {(a, b): [(file, line, written path)]}."""
        parent = tuple(parent)
        found = defaultdict(list)
        for scan in self.scans:
            m = tuple(scan.module)
            if len(m) <= len(parent) or m[: len(parent)] != parent:
                continue
            a = m[len(parent)]
            for absolute, line, written in scan.refs:
                if len(absolute) <= len(parent) or tuple(absolute[: len(parent)]) != parent:
                    continue
                name = absolute[len(parent)]
                if name in self.fs_children[parent]:
                    b = name
                else:
                    b = self.exports[parent].get(name)
                if b is None or b == a:
                    continue
                found[(a, b)].append((os.path.relpath(scan.path), line, written))
        return found

    def parents(self):
        return sorted(p for p, c in self.fs_children.items() if c)


def strongly_connected(nodes, edges):
    """Tarjan's algorithm; returns the components, each a sorted list."""
    graph = defaultdict(set)
    for a, b in edges:
        graph[a].add(b)
    index, low, on_stack, stack, result = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            result.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return result


def layers(nodes, edges):
    """Layer number per node of an acyclic graph: 0 for leaves, else 1 + the highest it uses."""
    uses = defaultdict(set)
    for a, b in edges:
        uses[a].add(b)
    level = {}

    def of(v, seen=()):
        if v not in level:
            if v in seen:
                return 0
            level[v] = 1 + max((of(w, seen + (v,)) for w in uses[v]), default=-1)
        return level[v]

    for v in nodes:
        of(v)
    return level


def self_test():
    """Checks the scanner on small crates written to a temporary folder; returns 0 or 1."""
    import tempfile

    crates = {
        # a -> b by `use crate::`, b -> a by `super::`: one cycle.
        "paths": {"lib.rs": "mod a; mod b;", "a.rs": "use crate::b::X;",
                  "b.rs": "fn f() { super::a::y(); }"},
        # d names `crate::Z`, which the root re-exports from c; c uses d.
        "reexport": {"lib.rs": "mod c; mod d; pub use c::{Z, W as V};", "d.rs": "use crate::V;",
                     "c.rs": "pub struct Z; pub struct W; fn g() { crate::d::h() }"},
        # Comments, strings, `pub(in ..)` and `$crate` are no dependency: no cycle.
        "ignored": {"lib.rs": "mod e; mod f;", "e.rs": "/// [`crate::f::G`]\nconst S: &str = \"crate::f::x\";\n"
                    "pub(in crate::e) fn p() {}\nmacro_rules! m { () => { $crate::f::g() } }",
                    "f.rs": "use crate::e::p;"},
        # Inside the folder module g: h -> i by `super::`, i -> h by a `crate::` path.
        "folder": {"lib.rs": "mod g;", "g/mod.rs": "mod h; mod i;", "g/h.rs": "use super::i::A;",
                   "g/i.rs": "use crate::g::{h::{self, B}};"},
        # An inline test module's `super::super::` leaves j for k; k uses j.
        "inline": {"lib.rs": "mod j; mod k;", "j.rs": "#[cfg(test)]\nmod tests { use super::super::k::T; }",
                   "k.rs": "use crate::j;"},
    }
    expected = {"paths": [[(), ["a", "b"]]], "reexport": [[(), ["c", "d"]]], "ignored": [],
                "folder": [[("g",), ["h", "i"]]], "inline": [[(), ["j", "k"]]]}
    failures = 0
    with tempfile.TemporaryDirectory() as root:
        for name, files in crates.items():
            for rel, text in files.items():
                path = os.path.join(root, name, "src", rel)
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path, "w", encoding="utf-8") as f:
                    f.write(text + "\n")
            crate = Crate(name, os.path.join(root, name, "src"))
            found = [[parent, comp] for parent in crate.parents()
                     for comp in strongly_connected(crate.fs_children[parent], crate.edges(parent))
                     if len(comp) > 1]
            if found != expected[name]:
                print(f"self-test {name}: found {found}, expected {expected[name]}", file=sys.stderr)
                failures += 1
    return 1 if failures else 0


def main(argv):
    if "--self-test" in argv:
        return self_test()
    show_layers = "--layers" in argv
    top_only = "--top-level" in argv
    rest = [a for a in argv if not a.startswith("--")]
    root = rest[0] if rest else os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "crates")
    cycles = 0
    for crate_dir in sorted(os.listdir(root)):
        src = os.path.join(root, crate_dir, "src")
        if not os.path.isdir(src):
            continue
        crate = Crate(crate_dir, src)
        for parent in crate.parents():
            if top_only and parent:
                continue
            nodes = crate.fs_children[parent]
            edges = crate.edges(parent)
            where = crate_dir + ("" if not parent else "::" + "::".join(parent))
            groups = [c for c in strongly_connected(nodes, edges) if len(c) > 1]
            for comp in groups:
                cycles += 1
                print(f"cycle in {where}: {', '.join(comp)}")
                members = set(comp)
                for (a, b), refs in sorted(edges.items()):
                    if a in members and b in members:
                        file, line, written = refs[0]
                        more = f" (+{len(refs) - 1} more)" if len(refs) > 1 else ""
                        print(f"  {a} -> {b}: {file}:{line} {written}{more}")
            if show_layers and not parent and not groups:
                level = layers(nodes, edges)
                print(f"{crate_dir} module layers (each uses only lower layers):")
                for k in range(max(level.values(), default=-1) + 1):
                    row = sorted(v for v in nodes if level[v] == k)
                    print(f"  {k}: {', '.join(row)}")
    if cycles:
        print(f"{cycles} module cycle(s) found", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
