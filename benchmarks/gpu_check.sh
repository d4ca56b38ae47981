#!/usr/bin/env bash
# The device check: one command, at most 8 minutes on one H100/H200 (Python 3.12, torch 2.11, no internet).
#
#   benchmarks/gpu_check.sh                # on the GPU machine; results under $OUT (or ./gpu-check-out)
#   benchmarks/gpu_check.sh --cpu-smoke    # here: every part tiny on the CPU (checks the script end to end)
#   VLC_CHECK_ONLY="train_bf16 reward_b1" benchmarks/gpu_check.sh   # only these parts (a rerun)
#
# Needs the wheelhouse (benchmarks/build_device_wheelhouse.sh, run here first): .whl/ and .gl/, carried by the
# device tool (README, "Running on a GPU"). Every part is time-boxed (gpu_check.py part) and the whole check
# stops starting parts at its deadline, so one failure costs only its own box. Results: OUT/summary.md (a
# table), OUT/summary.jsonl (every number), OUT/logs.tar.gz (each part's output).
set -uo pipefail
cd "$(dirname "$0")/.."
smoke=0
budget=${VLC_CHECK_SECONDS:-}
scale=1  # time boxes are sized for the GPU; the CPU smoke (a shared 2-core machine) gets 3x
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu-smoke) smoke=1; scale=3 ;;
    --budget) budget=$2; shift ;;
    -h|--help) sed -n 2,12p "$0"; exit 0 ;;
    *) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
out=${OUT:-$PWD/gpu-check-out}
logs=/tmp/vlc-gpu-check-logs  # $OUT brings back 8 files at most: the logs travel as one archive
rm -rf "$logs"
mkdir -p "$out" "$logs"
py=${PYTHON:-python3}
if ! "$py" -c "import torch" 2>/dev/null; then  # a traceback tells a newcomer nothing about what to do
  echo "error: $(command -v "$py" || echo "$py") has no torch: run it with the project's interpreter," \
    "PYTHON=.venv/bin/python bash $0, or with the venv activated" >&2
  exit 2
fi
export PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
[ -z "$budget" ] && budget=$((smoke == 1 ? 1800 : 470))
deadline=$((SECONDS + budget))

# --- what the machine lacks: wheels, the weights-free MiniLM tokenizer, the GL loaders --------------------
if [ -d .whl/minilm-tokenizer ]; then export VLC_MINILM_TOKENIZER=$PWD/.whl/minilm-tokenizer; fi
if [ "$smoke" = 0 ]; then
  PYTHONPATH=$PWD "$py" benchmarks/gpu_check.py env || exit $?  # no CUDA: says so and exits 3, before anything
  if ls .whl/*.whl >/dev/null 2>&1; then
    "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/vlc-site \
      .whl/*.whl || { echo "error: installing .whl/*.whl failed" >&2; exit 1; }
    export PYTHONPATH=$PWD:/tmp/vlc-site${PYTHONPATH:+:$PYTHONPATH}
  else
    echo "warning: no .whl/ wheelhouse (benchmarks/build_device_wheelhouse.sh): parts that need webdataset," \
      "gymnasium or metaworld will fail" >&2
    export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
  fi
  if ls .gl/*.deb >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    for f in .gl/*.deb; do dpkg -x "$f" /; done
    ldconfig
  fi
  if [ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ]; then
    export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  fi
  dev=cuda
else
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} CUDA_VISIBLE_DEVICES=
  "$py" benchmarks/gpu_check.py env --allow-cpu
  dev=cpu
fi
[ -d .whl ] && du -sb .whl .gl 2>/dev/null | awk '{printf "carried: %s %.1f MB\n", $2, $1 / 1e6}'

part() {  # part NAME BOX -- command...: time-boxed, skipped once the deadline is near
  local name=$1 box=$(($2 * scale))
  shift 2
  if [ -n "${VLC_CHECK_ONLY:-}" ] && [[ " $VLC_CHECK_ONLY " != *" $name "* ]]; then return; fi
  local left=$((deadline - SECONDS))
  if [ "$left" -lt 15 ]; then
    echo "{\"part\": \"$name\", \"status\": \"skipped (deadline)\", \"seconds\": 0, \"results\": [], \"lines\": []}" \
      >>"$logs/summary.jsonl"
    echo "[$name] skipped: the check's deadline is near"
    return
  fi
  [ "$box" -gt "$left" ] && box=$left
  "$py" benchmarks/gpu_check.py part --name "$name" --out "$logs" --timeout "$box" "$@"
}
peak() { echo "$py" benchmarks/gpu_check.py peak --name "$1" --; }

data=/tmp/vlc-gpu-check-data
rm -rf "$data" /tmp/vlc-gpu-check-runs
runs=/tmp/vlc-gpu-check-runs
if [ "$smoke" = 0 ]; then
  tb=(--clip vit-b32-random --batch 32 --frames 12 --steps 8 --warmup 2 --device cuda)
  rw=(--clip vit-b32-random --device cuda --steps 40)
  su=(--device cuda)
  es=(--device cuda --clip vit-b32-random --image-size 224 --text-tower none --steps 32 --rounds 2 --no-full-loop)
  tr=(--clip vit-b32-random --batch-size 32 --steps 24 --log-every 8 --save-every 1000 --warmup 2)
  shards=(--shards 16 --episodes 256 --size 128)
else
  tb=(--clip tiny --image-size 32 --batch 8 --frames 4 --steps 2 --warmup 1 --device cpu)
  rw=(--clip tiny --device cpu --steps 5)
  su=(--device cpu --updates 20)
  es=(--device cpu --clip tiny --image-size 64 --text-tower none --steps 8 --rounds 1 --no-full-loop)
  tr=(--clip tiny --image-size 32 --batch-size 8 --steps 3 --log-every 1 --save-every 1000 --warmup 1 --threads 1)
  shards=(--shards 4 --episodes 32 --size 64)
fi

# --- the parts, most important first ------------------------------------------------------------------------
# every module our code paths and the carried wheels import is on the machine or carried
part import_audit 40 -- "$py" benchmarks/gpu_check.py import-audit
part train_fp32 60 -- "$py" benchmarks/gpu_check.py train-bench --name train_fp32 --precision fp32 "${tb[@]}"
part train_bf16 50 -- "$py" benchmarks/gpu_check.py train-bench --name train_bf16 --precision bf16 "${tb[@]}"
"$py" benchmarks/gpu_check.py toy-shards --out "$data" "${shards[@]}"
# torchrun, 1 process (nccl on the GPU, gloo in the smoke): 4 steps cut at 2, then resumed; on a 1-GPU
# machine 2 processes must stop with one line
part torchrun_train_resume 90 -- "$py" benchmarks/gpu_check.py torchrun --data "$data" --runs "$runs" --device $dev
[ "$smoke" = 0 ] && part torchrun_two_procs_one_gpu 45 -- "$py" benchmarks/gpu_check.py two-procs --data "$data" \
  --runs "$runs"
part reward_b1 40 -- $(peak reward_b1) benchmarks/reward_step.py "${rw[@]}" --batch 1
part reward_b8 40 -- $(peak reward_b8) benchmarks/reward_step.py "${rw[@]}" --batch 8
part reward_b1_bf16 40 -- $(peak reward_b1_bf16) benchmarks/reward_step.py "${rw[@]}" --batch 1 --precision bf16
part sac_eager 30 -- $(peak sac_eager) benchmarks/sac_update.py "${su[@]}" --update-mode eager
part sac_compile 75 -- $(peak sac_compile) benchmarks/sac_update.py "${su[@]}" --update-mode compile
[ "$smoke" = 0 ] && part sac_graph 40 -- $(peak sac_graph) benchmarks/sac_update.py "${su[@]}" --update-mode graph
if [ "$smoke" = 0 ]; then
  part pytest_gpu 90 -- $(peak pytest_gpu) -m pytest -m gpu -q -p no:cacheprovider tests
else
  part pytest_gpu 90 -- "$py" -m pytest -m gpu -q -p no:cacheprovider --collect-only tests
fi
part train_loader_bf16 90 -- $(peak train_loader_bf16) -m vlcmodel train "${tr[@]}" --precision bf16 --no-augment \
  --shards "$data/train/train-*.tar" --out "$runs/loader" --device $dev
part train_bf16_compile 100 -- "$py" benchmarks/gpu_check.py train-bench --name train_bf16_compile --precision bf16 \
  --compile "${tb[@]}"
part train_fp32_compile 100 -- "$py" benchmarks/gpu_check.py train-bench --name train_fp32_compile --precision fp32 \
  --compile "${tb[@]}"
part env_steps 90 -- $(peak env_steps) benchmarks/sac_envsteps.py "${es[@]}"

"$py" benchmarks/gpu_check.py summary --out "$logs"
cp "$logs/summary.md" "$logs/summary.jsonl" "$out/"
tar -czf "$out/logs.tar.gz" -C "$logs" .
echo "summary: $out/summary.md, numbers: $out/summary.jsonl, every part's log: $out/logs.tar.gz ($SECONDS s in all)"
