#!/usr/bin/env bash
# The device check in one go, for a machine with an accelerator (`make gpu-check`; < 10 minutes):
#
#   bash experiments/gpu_check.sh [OUT_DIR]        # default runs/gpu_check; every result is JSON there
#
#   1. device.json         jax.devices() and each device's memory_stats() (bytes_limit, peak_bytes_in_use)
#   2. parity.json         the transformers parity tests (fp32 and bf16: tests/test_model_parity.py,
#                          test_sampling.py), when torch is importable; else {"skipped": "<why>"}
#   3. bench_rollout.json  bench_rollout.py, our side, at 448² and 896² (G = 5, 128 forced tokens)
#   4. bench_grpo_step.json  bench_grpo_step.py, our side (no TRL, no peak run)
#   5. memory_plan.json    the 7B memory plan (GiB per device, fsdp = 1 and fsdp = all devices, with and
#                          without fused attention) against device 0's real bytes_limit ("fits")
#   6. gpu_check.json      each step's exit status and seconds, the files above
#
# Dry-run on this CPU VM (2026-12-25, two sweep jobs on the cores): every step passes; see WORKSPACE
# "Scaling" for the seconds. An accelerator has not run it yet.
#
# Each step has its own time limit (timeout), so one hung step cannot eat the rest; a failed step is
# recorded and the script goes on. Exit status: 0 when every step passed.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/gpu_check}"
mkdir -p "$OUT"
PY="${PYTHON:-python}"
declare -A STATUS SECONDS_TAKEN

step() {  # step NAME LIMIT_S command...
  local name="$1" limit="$2"
  shift 2
  local t0=$SECONDS
  echo "== $name (limit ${limit}s)"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  STATUS[$name]=$?
  SECONDS_TAKEN[$name]=$((SECONDS - t0))
  echo "   status ${STATUS[$name]} in ${SECONDS_TAKEN[$name]}s (log: $OUT/$name.log)"
}

step device 120 "$PY" -c "
import json, jax
out = []
for d in jax.devices():
    try:
        stats = d.memory_stats() or {}
    except Exception as e:  # CPU devices have none
        stats = {'error': str(e)}
    out.append({'id': d.id, 'kind': d.device_kind, 'platform': d.platform, 'memory_stats': stats})
json.dump({'backend': jax.default_backend(), 'devices': out}, open('$OUT/device.json', 'w'), indent=1)
print(json.dumps(out[0]))
"

if "$PY" -c "import torch, transformers" 2> /dev/null; then
  step parity 240 "$PY" -m pytest -q -p no:cacheprovider tests/test_model_parity.py tests/test_sampling.py \
    --junitxml="$OUT/parity.xml"
  "$PY" - "$OUT" << 'EOF'
import json, sys, xml.etree.ElementTree as ET
out = sys.argv[1]
suite = ET.parse(f"{out}/parity.xml").getroot().iter("testsuite").__next__()
json.dump({k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")} | {"time_s": float(suite.get("time", 0))},
          open(f"{out}/parity.json", "w"), indent=1)
EOF
else
  echo '{"skipped": "torch or transformers is not importable here: the parity oracle is missing"}' > "$OUT/parity.json"
  STATUS[parity]=0
  SECONDS_TAKEN[parity]=0
fi

# The benches' own sides (--side=ours) take the model they run: the stand-in, written once here, and a copy
# whose image processor admits 896² (the stand-in's caps images at 448² pixels: 896² would bench 448² again).
step standin 120 "$PY" -c "
import json, shutil
from navimaster_jax.models.standin import write_standin
src = write_standin('$OUT/standin', 'standin', 0)
shutil.copytree(src, '$OUT/standin_896', dirs_exist_ok=True)
path = '$OUT/standin_896/preprocessor_config.json'
cfg = json.load(open(path))
cfg['size']['longest_edge'] = 896 * 896
json.dump(cfg, open(path, 'w'), indent=2)
print(src)
"
step bench_rollout_448 150 "$PY" experiments/bench_rollout.py --side=ours --size=448 \
  --model_dir="$OUT/standin" --result="$OUT/bench_rollout_448.json"
step bench_rollout_896 150 "$PY" experiments/bench_rollout.py --side=ours --size=896 \
  --model_dir="$OUT/standin_896" --result="$OUT/bench_rollout_896.json"
step bench_grpo_step 150 "$PY" experiments/bench_grpo_step.py --side=ours --nopeak --notrl \
  --model_dir="$OUT/standin" --result="$OUT/bench_grpo_step.json"

step memory_plan 180 "$PY" -c "
import json, importlib.util, jax
from navimaster_jax.train.config import validate
from navimaster_jax.workflows.memory_plan import memory_plan
spec = importlib.util.spec_from_file_location('c7b', 'configs/navimaster_7b.py')
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
n = jax.device_count()
stats = jax.devices()[0].memory_stats() or {}
limit = stats.get('bytes_limit')
out = {'devices': n, 'bytes_limit_gib': None if limit is None else limit / 2**30, 'plans': {}}
for fsdp in sorted({1, n}):
    c = mod.get_config('')
    c.mesh.fsdp, c.mesh.data = fsdp, n // fsdp
    for fused in (False, True):
        plan = memory_plan(validate(c), n, fused_attention=fused)
        key = f'fsdp{fsdp}_' + ('fused' if fused else 'materialised')
        out['plans'][key] = plan
        if limit is not None:
            out['plans'][key]['fits'] = plan['total'] <= limit / 2**30
json.dump(out, open('$OUT/memory_plan.json', 'w'), indent=1)
print(json.dumps({k: round(v['total'], 2) for k, v in out['plans'].items()}), out['bytes_limit_gib'])
"

{
  echo "{"
  first=1
  for name in "${!STATUS[@]}"; do
    [ $first -eq 1 ] || echo ","
    first=0
    printf '  "%s": {"status": %d, "seconds": %d}' "$name" "${STATUS[$name]}" "${SECONDS_TAKEN[$name]}"
  done
  echo ""
  echo "}"
} > "$OUT/gpu_check.json"
cat "$OUT/gpu_check.json"
for s in "${STATUS[@]}"; do [ "$s" -eq 0 ] || exit 1; done
exit 0
