#!/usr/bin/env python3
"""Import cycles between the files of each crate (issue 35). Two levels: the
crate's top modules (`use crate::a::b` / `crate::a::` names module a; a module's
folder counts as one node with it), and the files inside each module folder
(`super::x` or `crate::<folder>::x` names sibling file x; mod.rs, which declares
them, is left out). Prints each cycle; exit status 1 when there is one.
Usage: scripts/import_cycles.py [CRATES_DIR]"""
import os
import re
import sys


def code(path):
    """The file without comments and test modules (tests may use anything)."""
    text = re.sub(r"//[^\n]*", "", open(path).read())
    return text.split("#[cfg(test)]")[0]


def names(text, prefix):
    """First path segments after `prefix::`, including `prefix::{a, b::c}` groups."""
    found = set(re.findall(prefix + r"::([a-z_0-9]+)", text))
    for group in re.findall(prefix + r"::\{([^}]*)\}", text):
        found.update(p.strip().split("::")[0] for p in group.split(","))
    return found


def cycles(edges):
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            strong(v)
    return comps


def report(label, edges):
    comps = cycles(edges)
    for c in comps:
        links = [f"{a} -> {b}" for a in c for b in sorted(edges[a]) if b in c]
        print(f"{label}: cycle among {', '.join(c)}: {'; '.join(links)}")
    if not comps:
        print(f"{label}: no cycle ({len(edges)} files)")
    return len(comps)


root = sys.argv[1] if len(sys.argv) > 1 else "crates"
found = 0
for crate in sorted(os.listdir(root)):
    src = os.path.join(root, crate, "src")
    if not os.path.isdir(src):
        continue
    files = {}  # top module -> its files
    for d, _, fs in os.walk(src):
        for f in fs:
            if f.endswith(".rs"):
                rel = os.path.relpath(os.path.join(d, f), src)
                top = rel.split(os.sep)[0].removesuffix(".rs")
                if top not in ("lib", "main"):
                    files.setdefault(top, []).append(os.path.join(d, f))
    edges = {m: set() for m in files}
    for m, fs in files.items():
        for f in fs:
            edges[m].update(t for t in names(code(f), "crate") if t in files and t != m)
    found += report(crate, edges)
    # the files of each module folder
    for m in sorted(files):
        folder = os.path.join(src, m)
        if not os.path.isdir(folder):
            continue
        inner = {
            f.removesuffix(".rs"): os.path.join(folder, f)
            for f in os.listdir(folder)
            if f.endswith(".rs") and f != "mod.rs"
        }
        sub = {n: set() for n in inner}
        for n, f in inner.items():
            text = code(f)
            used = names(text, "super") | names(text, "crate::" + m)
            sub[n].update(t for t in used if t in inner and t != n)
        found += report(f"{crate}::{m}", sub)
sys.exit(1 if found else 0)
