#!/usr/bin/env bash
# Smoke test of the benchmark program (not of its timings): runs the already built mps-bench for a
# few seconds on one small model (fandisk from ../shared/data when present, else a generated
# shape; with MPS_REQUIRE_SHARED_DATA set, a data folder without fandisk is a failure), with the
# baseline, the threads table and one child-process scaling run, then checks that the JSON parses
# and carries the expected keys and invariants. Exits non-zero on failure.
#   usage: scripts/bench-smoke.sh [path/to/mps-bench]     (default build/bench/mps-bench)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bench="${1:-$root/build/bench/mps-bench}"
[[ -x "$bench" ]] || { echo "bench-smoke: $bench is not an executable (build target mps-bench)" >&2; exit 1; }

data="${MPS_DATA_DIR:-$root/../shared/data}"
if [[ -d "$data" && ! -f "$data/fandisk.ply" && -n "${MPS_REQUIRE_SHARED_DATA:-}" &&
      "${MPS_REQUIRE_SHARED_DATA}" != 0 ]]; then
  echo "bench-smoke: $data has no fandisk.ply, and MPS_REQUIRE_SHARED_DATA makes that a failure" >&2
  exit 1
fi
if [[ -f "$data/fandisk.ply" ]]; then
  models=(--data-dir "$data" --models fandisk --no-igea)
  echo "bench-smoke: model fandisk from $data"
else
  models=(--no-data --generated=4000)
  echo "bench-smoke: no $data/fandisk.ply, using a generated shape"
fi

out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
timeout 240 "$bench" "${models[@]}" --quick --threads-list 1,2 --pcl-models fandisk,generated-bumpy-sphere --pcl-pairs 1 \
  --scaling-model generated --scaling-fractions 0.5,1 --generated=4000 \
  --json "$out/results.json" --markdown "$out/results.md" >"$out/stdout.md" 2>"$out/stderr.log" || {
  echo "bench-smoke: mps-bench failed" >&2; cat "$out/stderr.log" >&2; exit 1; }

for section in "## Table 1" "## Fidelity and size" "## Table 2" "## Scaling" "## Threads" "## Where the time goes"; do
  grep -q "^$section" "$out/results.md" || { echo "bench-smoke: Markdown lacks '$section'" >&2; exit 1; }
done

# Reconstruction RMS of both synthesis variants, relative to the bounding box's largest side: the
# issue's bar of 1e-6, the floor for scans (at e6f365f: fandisk 5.1e-10, the generated shape
# 6.8e-10, in both variants).
max_rms=1e-6
# Expected keys and invariants that hold whatever the timings.
checks='
  (.machine.cpu_model | type == "string") and (.machine.logical_cpus >= 1)
  and (.build.compiler | length > 0) and (.commit | type == "string") and (.date_utc | length > 0)
  and (.models | length >= 1)
  and all(.models[]; (has("error") | not)
      and (.ours.level_points | length >= 2)
      and (.ours.level_points[-1] == .points)
      and ([.ours.level_points | . as $p | range(1; length) | $p[.] > $p[. - 1]] | all)
      and (.ours.analysis.best_seconds > 0)
      and (.ours.analysis_stages | length >= 1)
      and (.ours.analysis_knn_queries_per_input_point > 0)
      and (.ours.synthesis_exact.rms_error | type == "number")
      and (.ours.synthesis_fast.rms_error | type == "number")
      and (.ours.synthesis_exact.rms_error <= $max_rms)
      and (.ours.synthesis_fast.rms_error <= $max_rms)
      and (.ours.structure_bytes > 0)
      and (.multiscale.synthesis_reproduces_analysis == true)
      and (.ratio_ours_over_multiscale.analysis > 0)
      and (.ratio_ours_over_multiscale.synthesis_exact > 0))
  and (.threads_scaling.runs | length == 2)
  and all(.threads_scaling.runs[]; .ours_analysis_seconds > 0 and (.identical_to_first | type == "boolean"))
  and (.scaling.runs | length == 2)
  and all(.scaling.runs[]; (has("error") | not) and .points > 0 and .analysis_seconds > 0
      and .synthesis_exact_seconds > 0 and .peak_rss_analysis_bytes > 0)
  and (.scaling.runs[0].points < .scaling.runs[1].points)
  and ((.pcl_peer | has("skipped"))
       or ((.pcl_peer.models | length >= 1)
           and all(.pcl_peer.models[]; (has("error") | not) and .median_ratio_analysis > 0
               and .median_ratio_synthesis_exact > 0 and .pairs[0].pcl_output_points > 0)))
'
if command -v jq >/dev/null; then
  jq -e --argjson max_rms "$max_rms" "$checks" "$out/results.json" >/dev/null || {
    echo "bench-smoke: results.json misses expected keys or invariants:" >&2; cat "$out/results.json" >&2; exit 1; }
elif command -v python3 >/dev/null; then
  # Without jq: parse and check the keys that matter most.
  python3 - "$out/results.json" "$max_rms" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
max_rms = float(sys.argv[2])
assert r["machine"]["logical_cpus"] >= 1 and r["build"]["compiler"] and r["date_utc"]
assert r["models"], "no model"
for m in r["models"]:
    assert "error" not in m, m.get("error")
    lp = m["ours"]["level_points"]
    assert len(lp) >= 2 and lp[-1] == m["points"] and all(a < b for a, b in zip(lp, lp[1:])), lp
    assert m["ours"]["analysis"]["best_seconds"] > 0 and m["ours"]["analysis_stages"]
    assert isinstance(m["ours"]["synthesis_exact"]["rms_error"], (int, float))
    assert isinstance(m["ours"]["synthesis_fast"]["rms_error"], (int, float))
    for v in ("synthesis_exact", "synthesis_fast"):
        assert m["ours"][v]["rms_error"] <= max_rms, (v, m["ours"][v]["rms_error"])
    assert m["multiscale"]["synthesis_reproduces_analysis"] is True
    assert m["ratio_ours_over_multiscale"]["analysis"] > 0
assert len(r["threads_scaling"]["runs"]) == 2
runs = r["scaling"]["runs"]
assert len(runs) == 2 and all("error" not in s and s["peak_rss_analysis_bytes"] > 0 for s in runs)
assert runs[0]["points"] < runs[1]["points"]
peer = r["pcl_peer"]
if "skipped" not in peer:
    assert len(peer["models"]) >= 1, peer
    for m in peer["models"]:
        assert "error" not in m, m.get("error")
        assert m["median_ratio_analysis"] > 0 and m["median_ratio_synthesis_exact"] > 0
        assert m["pairs"][0]["pcl_output_points"] > 0
PY
else
  echo "bench-smoke: needs jq or python3 to check the JSON" >&2; exit 1
fi
echo "bench-smoke: ok ($(jq -r '.models[0] | "\(.name), RMS exact \(.ours.synthesis_exact.rms_error) fast \(.ours.synthesis_fast.rms_error)"' "$out/results.json" 2>/dev/null || echo model), $(wc -c <"$out/results.json") bytes of JSON)"
