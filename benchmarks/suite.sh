#!/usr/bin/env bash
# The validation suite every default answers to: the real multi-view sets of ../shared/validation
# (kept outside the project) and four unseen-object synth splits of pairs at most 90 deg apart,
# plain and textured, small (128 px images) and large (320 px). The splits are rendered once
# (seconds each) into DATA; then `dvm eval --suite` scores every set in one table and compares
# it, pair by pair, with the committed report of the default (benchmarks/suite-default.json).
#
# usage: benchmarks/suite.sh [DATA (default: data/suite)] [OUT (default: suite)] [dvm eval options...]
# writes OUT.json (the report), OUT.md (its tables, the flipped pairs) and OUT-results/ (the results)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
data=${1:-data/suite}
out=${2:-suite}
shift $(( $# > 2 ? 2 : $# ))
split() {  # name, image side, textured share, seed
  [ -f "$data/$1/gt.jsonl" ] || dvm synth "$data/$1" --split test --objects 60 --views 10 \
    --pairs-per-object 2 --max-angle 90 --size "$2" --textured-share "$3" --seed "$4"
}
split synth-plain-small 128 0 153
split synth-plain-large 320 0 345
split synth-textured-small 128 1 156
split synth-textured-large 320 1 348
sets=(--suite "$data")
real="$here/../../shared/validation"
if [ -d "$real" ]; then sets=(--suite "$real" "${sets[@]}"); else echo "no $real: synth splits only" >&2; fi
base=()
[ -f "$here/suite-default.json" ] && base=(--baseline "$here/suite-default.json")
dvm eval "${sets[@]}" "${base[@]}" -o "$out.json" --markdown "$out.md" --save-results "$out-results" "$@"
