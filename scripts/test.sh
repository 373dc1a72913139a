#!/usr/bin/env bash
# Run the whole test suite: one pytest process per test folder, so a crash inside one native SDK
# (OpenNI2, Aravis, Open3D) cannot hide the results of the others. Prints a summary; exits 1 if any
# folder failed. Extra arguments go to every pytest run.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
start=$(date +%s)
failed=()
summary=()
for dir in tests/*/; do
  name=$(basename "$dir")
  [ "$name" = "data" ] && continue
  ls "$dir"/test_*.py >/dev/null 2>&1 || continue
  t0=$(date +%s)
  echo "=== tests/$name" >&2
  "$PY" -m pytest -q "$dir" "$@"
  rc=$?
  dt=$(( $(date +%s) - t0 ))
  # 5 = no tests collected (all skipped at collection)
  if [ $rc -ne 0 ] && [ $rc -ne 5 ]; then failed+=("$name"); summary+=("FAIL  $name  ${dt}s (exit $rc)")
  else summary+=("ok    $name  ${dt}s"); fi
done
echo
echo "test summary ($(( $(date +%s) - start )) s in all):"
printf '  %s\n' "${summary[@]}"
if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi
