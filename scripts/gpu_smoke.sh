#!/usr/bin/env bash
# GPU smoke check: a tiny LaPla fine-tune with the DeepSpeed strategy (ZeRO-2, bf16) on CUDA, then a
# throughput run of a mid-size Emu3 language model with LaPla's LoRA recipe (tokens/s, model FLOPs
# utilisation). Writes <out>/{env.txt,finetune.json,throughput.json} and prints a summary.
#
#   scripts/gpu_smoke.sh [--dry-run] [--steps N] [OUT_DIR]     (default OUT_DIR: smoke-out)
#
# --dry-run checks what runs without a GPU (the DeepSpeed strategy for CUDA, the mid preset's
# size and FLOPs) and prints the commands. PEAK_TFLOPS=<dense bf16 TFLOP/s> sets the MFU
# denominator for a device the table in scripts/gpu_smoke.py lacks.
set -euo pipefail
cd "$(dirname "$0")/.."

DRY=0
STEPS=20
OUT=smoke-out
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --steps) STEPS="$2"; shift ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) OUT="$1" ;;
  esac
  shift
done
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}" MLFLOW_DISABLE_TELEMETRY=true DS_ACCELERATOR=cuda

FINETUNE=("$PY" scripts/gpu_smoke.py finetune --device cuda --out "$OUT/finetune")
THROUGHPUT=("$PY" scripts/gpu_smoke.py throughput --device cuda --preset mid --steps "$STEPS" --out "$OUT")

if [ "$DRY" = 1 ]; then
  DS_ACCELERATOR=cpu "$PY" scripts/gpu_smoke.py plan
  echo "would run: ${FINETUNE[*]}"
  echo "would run: ${THROUGHPUT[*]}"
  exit 0
fi

mkdir -p "$OUT"
{
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  "$PY" -c "import torch, deepspeed; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
'devices', torch.cuda.device_count(), 'deepspeed', deepspeed.__version__)"
} | tee "$OUT/env.txt"
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: nothing to smoke-test')"

echo "== tiny fine-tune, DeepSpeed ZeRO-2 on CUDA"
"${FINETUNE[@]}" > "$OUT/finetune.log" 2>&1 || { tail -40 "$OUT/finetune.log"; echo "fine-tune FAILED" >&2; exit 1; }
cp "$OUT/finetune/finetune.json" "$OUT/finetune.json"
echo "== throughput, mid preset ($STEPS steps)"
"${THROUGHPUT[@]}" > "$OUT/throughput.log" 2>&1 || { tail -40 "$OUT/throughput.log"; echo "throughput FAILED" >&2; exit 1; }

"$PY" - "$OUT" <<'PYEOF'
import json, sys
out = sys.argv[1]
f = json.load(open(f"{out}/finetune.json"))
t = json.load(open(f"{out}/throughput.json"))
print(f"fine-tune: {f['strategy']} ZeRO-{f['zero_stage']} bf16={f['bf16']} on {f['device_name']}: "
      f"{f['global_step']} steps, loss {f['losses'][0]:.3f} -> {f['losses'][-1]:.3f}, "
      f"peak {f['peak_memory_mb']:.0f} MiB, {f['seconds']:.1f} s")
mfu = f"{100 * t['mfu']:.1f} %" if t["mfu"] is not None else "n/a (set PEAK_TFLOPS)"
print(f"throughput: {t['preset']} ({t['parameters_frozen'] / 1e9:.2f} B frozen, {t['parameters_trained'] / 1e6:.1f} M "
      f"LoRA, seq {t['shape']['seq']}, batch {t['shape']['batch']}) on {t['device_name']}: "
      f"{t['tokens_per_s']:,.0f} tokens/s, {t['achieved_tflops']:.1f} TFLOP/s, MFU {mfu}, "
      f"peak {t['peak_memory_mb']:.0f} MiB")
PYEOF
