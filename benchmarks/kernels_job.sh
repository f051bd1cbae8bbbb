#!/usr/bin/env bash
# One GPU call for the rlwg kernels, run from the repo root on the device machine with $OUT set:
# build rlwg._C for sm_90 with ptxas's resource report, check the CUDA kernels against the CPU ones,
# time eager / compile / ext (and ext_tiled for DTRI) beside the copy bandwidth, then one Nsight
# Compute profile of each op where ncu exists. Everything lands in $OUT; the last lines printed are the
# tables.
#   JOB_S=560 bash benchmarks/kernels_job.sh
set -u
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD
JOB_S=${JOB_S:-560}  # seconds for the whole job (the call's limit less the transfers)
# OPS="so3_geodesic ..." times only those ops (benchmarks/kernels.py --ops); NO_NCU=1 skips the profiles
T0=$(date +%s)
left() { echo $(( JOB_S - ( $(date +%s) - T0 ) )); }
mkdir -p $OUT
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem,temperature.gpu --format=csv,noheader | tee $OUT/gpu.txt
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a $OUT/gpu.txt

# nvcc reads NVCC_APPEND_FLAGS: the resource report without touching setup.py
NVCC_APPEND_FLAGS="-Xptxas -v" FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16 \
  timeout 240 python3 setup.py build_ext --inplace > $OUT/build.log 2>&1 || { tail -n 40 $OUT/build.log; exit 1; }
grep -E "Compiling entry|registers|spill" $OUT/build.log | sed -E "s/.*entry function '([^']*)'.*/\1/" \
  | (c++filt 2>/dev/null || cat) > $OUT/ptxas.txt
so=$(ls rlwg/_C*.so)
if command -v cuobjdump > /dev/null; then
  cuobjdump -sass $so > $OUT/sass.txt 2>&1
  echo "SASS: $(grep -c 'LDG.E.128' $OUT/sass.txt) LDG.E.128, $(grep -cE '\b(LDL|STL)\b' $OUT/sass.txt) LDL/STL"
fi
echo "[job] built in $(( $(date +%s) - T0 )) s"

timeout 150 python3 -m pytest -q -x -p no:cacheprovider tests/ops/test_cuda_vs_cpu.py > $OUT/tests.log 2>&1
echo "[job] tests rc $?: $(tail -n 1 $OUT/tests.log)"

ncu_s=0
[ -z "${NO_NCU:-}" ] && command -v ncu > /dev/null && ncu_s=150  # kept back for the profiles
if [ $(( $(left) - ncu_s - 120 )) -lt 60 ]; then  # the timings come first: too little left for both
  echo "[job] $(left) s left: too little for the timings and the profiles; profiles skipped (JOB_S >= 480 runs both)"
  ncu_s=0
fi
timeout $(( $(left) - ncu_s - 10 )) python3 benchmarks/kernels.py --device cuda --budget-s $(( $(left) - ncu_s - 120 )) \
  ${OPS:+--ops $OPS} --json $OUT/kernels_cuda.json > $OUT/kernels.log 2>&1
echo "[job] benchmark rc $? after $(( $(date +%s) - T0 )) s"
if [ $ncu_s -gt 0 ] && [ $(left) -gt 40 ]; then
  timeout $(( $(left) - 5 )) python3 benchmarks/kernels.py --device cuda --ncu-only --json $OUT/kernels_ncu.json \
    > $OUT/ncu.log 2>&1
  echo "[job] ncu rc $? after $(( $(date +%s) - T0 )) s"
else
  echo "[job] ncu: not on the PATH or no time left"
fi
echo "ptxas: $(grep -c 'registers' $OUT/ptxas.txt) kernels, $(grep -cE '[1-9][0-9]* bytes spill' $OUT/ptxas.txt) with spills"
grep -A2 -E "^void .*(dtri_tiled_kernel<float|dtri_kernel<float|so3_kernel<float|logprob_backward_kernel<c10::BFloat16, 8)" \
  $OUT/ptxas.txt | grep -vE "^--" | sed -E 's/rlwg::\(anonymous namespace\):://; s/\(.*//; s/ptxas info *: //' \
  | paste - - - | cut -c1-200
sed -n '/^| op /,$p' $OUT/kernels.log | head -n 60
tail -n 25 $OUT/ncu.log 2>/dev/null
