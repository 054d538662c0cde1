#!/usr/bin/env python3
"""List import cycles between the crate's modules (issue 18): every `crate::a::b` path in a
file of src/ is an arrow from that file's module to the module it names. Modules are the
top-level folders and files of src/ (`io`, `model`, `train`, `metrics.rs`...).
Exit 1 if there is a cycle, printing each one.

At the module level it also checks the pipeline's order (LAYERS, the order of src/lib.rs):
a module may import from its own layer and the layers listed before it, never from a later
one; exit 1 otherwise.

usage: scripts/import_cycles.py [--files]   (--files: cycles at the level of single files)
"""
import os
import re
import sys

SRC = os.path.join(os.path.dirname(__file__), "..", "src")
by_file = "--files" in sys.argv


def module_of(path):
    rel = os.path.relpath(path, SRC)[:-3].split(os.sep)
    if by_file:
        if rel[-1] == "mod":
            rel = rel[:-1]
        return "::".join(rel) or "lib"
    return rel[0] if rel[0] not in ("lib", "main") else rel[0]


def target(parts, known):
    # The longest known module prefix of a crate:: path.
    for n in range(len(parts), 0, -1):
        name = "::".join(parts[:n])
        if name in known:
            return name
    return None


files = []
for root, _, names in os.walk(SRC):
    files += [os.path.join(root, n) for n in names if n.endswith(".rs")]
# Files that are whole test modules (`#[cfg(test)] mod name;` in their parent) do not count.
test_files = set()
for f in files:
    for m in re.finditer(r"#\[cfg\([^\]]*\btest\b[^\]]*\)\]\s*(?:pub\s+)?mod\s+([a-z_0-9]+)\s*;", open(f).read()):
        d = os.path.dirname(f)
        test_files.add(os.path.normpath(os.path.join(d, m.group(1) + ".rs")))
        test_files.add(os.path.normpath(os.path.join(d, m.group(1), "mod.rs")))
files = [f for f in files if os.path.normpath(f) not in test_files]
known = {module_of(f) for f in files}
edges = {m: set() for m in known}
pat = re.compile(r"crate::([a-z_][a-z0-9_]*(?:::[a-z_][a-z0-9_]*)*)")
for f in files:
    src = module_of(f)
    text = open(f).read()
    # Tests may reach anywhere; only non-test code counts (a file's test modules come last).
    text = re.split(r"#\[cfg\([^\]]*\btest\b[^\]]*\)\]\s*(?:pub\s+)?mod\s", text)[0]
    # Comments name modules without importing them.
    text = "\n".join(line.split("//")[0] for line in text.splitlines())
    for m in pat.finditer(text):
        t = target(m.group(1).split("::"), known)
        if t and t != src and not (by_file and (t.startswith(src + "::") or src.startswith(t + "::"))):
            edges[src].add(t)
# Cycles: strongly connected components with more than one module.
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
    inner = [f"{a} -> {b}" for a in c for b in sorted(edges[a]) if b in c]
    print("cycle among " + ", ".join(c) + ": " + "; ".join(inner))

# The pipeline, bottom up: base, files, the renderer, the config, frames to network inputs,
# kernels, networks, run folders, inference, training and evaluation, the command line.
LAYERS = [
    {"backend", "metrics", "pool", "progress", "rng"},
    {"io"},
    {"render"},
    {"config"},
    {"data"},
    {"ops"},
    {"model"},
    {"run_dir"},
    {"infer"},
    {"train", "eval"},
    {"cli"},
    {"lib", "main"},
]
upward = []
if not by_file:
    layer = {m: i for i, group in enumerate(LAYERS) for m in group}
    for m in sorted(known):
        if m not in layer:
            upward.append(f"{m} is in no layer: add it to LAYERS in scripts/import_cycles.py")
    for a in sorted(edges):
        for b in sorted(edges[a]):
            if a in layer and b in layer and layer[b] > layer[a]:
                upward.append(f"{a} -> {b} points up the pipeline")
    for u in upward:
        print(u)
sys.exit(1 if comps or upward else 0)
