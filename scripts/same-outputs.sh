#!/usr/bin/env bash
# Whether two builds of `neft` make the same outputs: runs `neft all` on the
# built-in synthetic data (built-in renderer) with each binary in its own folder
# and compares every file byte for byte, except
#   - in JSON files, the fields that are timings or name the binary (seconds,
#     samples_per_s, timings, and in the cache records key, build and
#     output_manifest_sha256, which hash them);
#   - the figures (training.png, mpjpe.png), compared by size only: their text is
#     drawn by the plotting library's rasteriser, not by the pipeline;
#   - recorded hashes (`sha256` beside a `path`) of files that are the same only
#     in the sense above (their bytes hold timings).
# Usage: scripts/same-outputs.sh OLD_NEFT NEW_NEFT [WORK_DIR]
# Exit 0 when everything else is identical; 1 with the differing files listed.
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 OLD_NEFT NEW_NEFT [WORK_DIR]" >&2; exit 2; }
old=$(realpath "$1"); new=$(realpath "$2")
root="$(cd "$(dirname "$0")/.." && pwd)"
work=${3:-$(mktemp -d)}
mkdir -p "$work"
for side in old new; do
  bin=$old; [ "$side" = new ] && bin=$new
  dir="$work/$side"
  if [ ! -f "$dir/done" ]; then
    rm -rf "$dir"; mkdir -p "$dir"
    cp "$root/neft.toml" "$dir/"
    (cd "$dir" && "$bin" all --config neft.toml --set render.engine=builtin > all.log 2>&1) \
      || { echo "$side: neft all failed, see $dir/all.log" >&2; exit 1; }
    touch "$dir/done"
  fi
done
python3 - "$work/old/runs" "$work/new/runs" <<'PY'
import json, os, struct, sys
old, new = sys.argv[1], sys.argv[2]
TIMING = {"seconds", "samples_per_s", "timings"}
RECORD = {"key", "build", "output_manifest_sha256"}
FIGURES = {"training.png", "mpjpe.png"}
def files(root):
    out = set()
    for d, _, fs in os.walk(root):
        for f in fs:
            out.add(os.path.relpath(os.path.join(d, f), root))
    return out
loose = set()  # files equal only with timings or figure text aside
def loosely(path):
    return any(path.endswith(l) for l in loose)
def strip(v, drop):
    if isinstance(v, dict):
        hashed = isinstance(v.get("path"), str) and loosely(v["path"])
        return {k: strip(x, drop) for k, x in v.items()
                if k not in drop and not (hashed and k == "sha256")}
    if isinstance(v, list):
        return [strip(x, drop) for x in v]
    return v
def png_size(b):
    return struct.unpack(">II", b[16:24]) if b[:8] == b"\x89PNG\r\n\x1a\n" else None
a, b = files(old), files(new)
bad = [f"only in old: {f}" for f in sorted(a - b)] + [f"only in new: {f}" for f in sorted(b - a)]
def equal(f):
    x = open(os.path.join(old, f), "rb").read()
    y = open(os.path.join(new, f), "rb").read()
    if x == y:
        return True
    name = os.path.basename(f)
    if name in FIGURES:
        if png_size(x) and png_size(x) == png_size(y):
            loose.add(f)
            return True
    elif f.endswith(".json"):
        drop = TIMING | (RECORD if "/.state/" in "/" + f else set())
        if strip(json.loads(x), drop) == strip(json.loads(y), drop):
            loose.add(f)
            return True
    return False
# A manifest hashes files that may themselves be equal only loosely: compare
# until nothing more is found equal.
pending = sorted(a & b)
while True:
    left = [f for f in pending if not equal(f)]
    if len(left) == len(pending):
        break
    pending = left
same = len(a & b) - len(pending)
bad += [f"differs: {f}" for f in pending]
print(f"{same} of {len(a | b)} files the same (timings and figure text aside)")
for line in bad:
    print(line)
sys.exit(1 if bad else 0)
PY
