#!/usr/bin/env python3
"""List functions of src/ longer than a limit (issue 18: no function over about 80 lines
outside the kernels). A function's length is counted from its `fn` line to its closing brace.
Test code (`#[cfg(test)]` modules and *_tests.rs files) and the kernels (src/ops, whose
loops are written out for speed) are not counted. Exit 1 if any function is over the limit.

usage: scripts/long_functions.py [--limit N]   (default 80)
"""
import os
import re
import sys

SRC = os.path.join(os.path.dirname(__file__), "..", "src")
LIMIT = int(sys.argv[sys.argv.index("--limit") + 1]) if "--limit" in sys.argv else 80
EXEMPT = ("ops" + os.sep,)
FN = re.compile(r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(unsafe\s+)?fn\s+(\w+)")


def code_only(line):
    # Drop string literals and line comments, so that braces inside them do not count.
    line = re.sub(r'"(\\.|[^"\\])*"', '""', line)
    line = re.sub(r"'(\\.|[^'\\])'", "''", line)
    return line.split("//", 1)[0]


def skip_item(lines, i):
    """Index of the line after the item starting at line i (a `mod x;` or a braced block)."""
    depth, opened = 0, False
    while i < len(lines):
        code = code_only(lines[i])
        if not opened and code.strip().endswith(";") and "{" not in code:
            return i + 1
        depth += code.count("{") - code.count("}")
        opened = opened or "{" in code
        i += 1
        if opened and depth <= 0:
            return i
    return i


def functions(path):
    lines = open(path, encoding="utf-8").read().split("\n")
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip().startswith("#[cfg(") and "test" in lines[i] and "not(test)" not in lines[i]:
            i = skip_item(lines, i + 1)  # test code: the item under the attribute
            continue
        m = FN.match(lines[i])
        if not m:
            i += 1
            continue
        depth, opened, j = 0, False, i
        while j < len(lines):
            code = code_only(lines[j])
            if not opened and ";" in code and "{" not in code:
                break  # a declaration without a body (trait method)
            depth += code.count("{") - code.count("}")
            opened = opened or "{" in code
            if opened and depth <= 0:
                break
            j += 1
        if opened:
            out.append((m.group(5), i + 1, j - i + 1))
        i += 1  # nested functions are listed too
    return out


over = []
for root, _, names in os.walk(SRC):
    for n in sorted(names):
        path = os.path.join(root, n)
        rel = os.path.relpath(path, SRC)
        if not n.endswith(".rs") or n.endswith("_tests.rs") or rel.startswith(EXEMPT):
            continue
        for name, line, length in functions(path):
            if length > LIMIT:
                over.append((length, f"src/{rel}:{line}", name))
for length, where, name in sorted(over, reverse=True):
    print(f"{length:4d} lines  {where}  {name}")
if over:
    print(f"{len(over)} function(s) over {LIMIT} lines")
sys.exit(1 if over else 0)
