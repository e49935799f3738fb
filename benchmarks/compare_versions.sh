#!/usr/bin/env bash
# Paired throughput of two versions in one run: scenario 1, 2048 x 10 s, run_sweep steady
# state (M flight-steps/s), the given revision and the working tree alternated three times.
#   bash benchmarks/compare_versions.sh REV [PYTHON]
# The machine is noisy: read the pairs, not one number.
set -euo pipefail
rev=${1:?a git revision to compare with}
python=${2:-python}
root=$(cd "$(dirname "$0")/.." && pwd)
old=$(mktemp -d)
git -C "$root" worktree add -q --detach "$old" "$rev"
trap 'git -C "$root" worktree remove --force "$old"' EXIT
export MPLBACKEND=Agg XLA_FLAGS="${XLA_FLAGS:---xla_force_host_platform_device_count=$(nproc)}"
code='
import time, quadjax
sc = quadjax.build(1, duration=10.0)
spec = quadjax.SweepSpec(2048, 0.4)
quadjax.run_sweep(sc, spec, chunk=2048)
t = time.perf_counter(); quadjax.run_sweep(sc, spec, chunk=2048); dt = time.perf_counter() - t
print(f"{2048 * 10000 / dt / 1e6:.2f}")
'
for i in 1 2 3; do
  for side in "$rev:$old" "working tree:$root"; do
    echo "${side%%:*} $(cd /tmp && PYTHONPATH="${side#*:}" "$python" -c "$code" 2>/dev/null | tail -1)"
  done
done
