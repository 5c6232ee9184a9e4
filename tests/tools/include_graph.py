#!/usr/bin/env python3
"""The include graph's rule (docs/ARCHITECTURE.md): server/ and proto/ include only themselves,
core's public headers, core/process and the generated stubs; core includes neither. Every quoted
#include of those folders must resolve there, so nothing under server/src or proto/src reaches
into client/, tests/, tools/ or bench/. Exits 1 naming each include that breaks the rule."""
import pathlib
import re
import sys

root = pathlib.Path(sys.argv[1])
# Where each folder's quoted includes may resolve, besides the including file's own folder.
allowed = {
    "core/src": ["core/src", "core/include"],
    "core/include": ["core/include"],
    "proto/src": ["proto/src", "proto/include", "core/include"],
    "proto/include": ["proto/include", "core/include"],
    "server/src": ["server/src", "proto/include", "core/include", "core/process"],
}
generated = re.compile(r'^(mps/v1/|grpc/health/v1/)')  # protoc's stubs, made at build time
include = re.compile(r'^\s*#\s*include\s+"([^"]+)"')
broken = []
for folder, bases in allowed.items():
    for path in sorted((root / folder).rglob("*")):
        if path.suffix not in (".h", ".cpp"):
            continue
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            m = include.match(line)
            if not m or generated.match(m[1]):
                continue
            candidates = [path.parent / m[1]] + [root / b / m[1] for b in bases]
            if not any(c.is_file() for c in candidates):
                broken.append(f"{path.relative_to(root)}:{number}: \"{m[1]}\" is outside "
                              f"{', '.join(bases)}")
for b in broken:
    print(b)
print(f"include graph: {len(broken)} include(s) outside the rule")
sys.exit(1 if broken else 0)
