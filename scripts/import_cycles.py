#!/usr/bin/env python3
"""Import cycles between the files of each crate (issue 35): reads every
`use crate::a::b` / `crate::a::` path in crates/*/src, maps it to the file (module)
it names, and prints each cycle of the file graph. Exit status 1 when there is one.
A module's own submodules (`mod.rs` and its folder) count as one file with it.
Usage: scripts/import_cycles.py [CRATES_DIR]"""
import os
import re
import sys

root = sys.argv[1] if len(sys.argv) > 1 else "crates"
found = 0
for crate in sorted(os.listdir(root)):
    src = os.path.join(root, crate, "src")
    if not os.path.isdir(src):
        continue
    # module name (first path segment under src) -> files
    files = {}
    for d, _, fs in os.walk(src):
        for f in fs:
            if f.endswith(".rs"):
                rel = os.path.relpath(os.path.join(d, f), src)
                top = rel.split(os.sep)[0].removesuffix(".rs")
                if top in ("lib", "main"):
                    continue
                files.setdefault(top, []).append(os.path.join(d, f))
    edges = {m: set() for m in files}
    for m, fs in files.items():
        for f in fs:
            text = open(f).read()
            # drop comments and test modules (tests may use anything)
            text = re.sub(r"//[^\n]*", "", text)
            text = text.split("#[cfg(test)]")[0]
            for target in re.findall(r"crate::([a-z_0-9]+)", text):
                if target in files and target != m:
                    edges[m].add(target)
            # `use crate::{a, b::c}`
            for group in re.findall(r"crate::\{([^}]*)\}", text):
                for part in group.split(","):
                    t = part.strip().split("::")[0]
                    if t in files and t != m:
                        edges[m].add(t)
    # cycles: strongly connected components with more than one module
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
    for c in comps:
        found += 1
        links = [f"{a} -> {b}" for a in c for b in sorted(edges[a]) if b in c]
        print(f"{crate}: cycle among {', '.join(c)}: {'; '.join(links)}")
    if not comps:
        print(f"{crate}: no cycle ({len(files)} modules)")
sys.exit(1 if found else 0)
