#!/usr/bin/env bash
# The real-time soak (not in CI: an hour): flies the process set for --duration seconds and
# samples every process's resident memory (VmRSS, /proc) every --period seconds. It passes when
# each process's RSS at the end is within --tolerance percent of its RSS once warmed up
# (--warmup seconds in), nothing was restarted, and the run ended as it should (exit 0).
#
#   tools/soak.sh                                # 1 hour on deploy/sim.toml, a release build
#   tools/soak.sh --manifest deploy/sim-wire.toml --duration 600
#   OMAV=target/debug/omav tools/soak.sh ...     # another build of omav
#
# Writes DIR/rss.csv (t_s,pid,process,rss_kb,rss_anon_kb), DIR/up.json (omav up --json),
# DIR/summary.txt. Paths are the repository's (the script runs from its root).
set -euo pipefail
cd "$(dirname "$0")/.."

manifest=deploy/sim.toml duration=3600 period=10 warmup=120 tolerance=1 out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --manifest) manifest=$2; shift 2 ;;
    --duration) duration=$2; shift 2 ;;
    --period) period=$2; shift 2 ;;
    --warmup) warmup=$2; shift 2 ;;
    --tolerance) tolerance=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    *) echo "tools/soak.sh: unknown argument $1 (--manifest, --duration, --period, --warmup, --tolerance, --out)" >&2; exit 2 ;;
  esac
done
for n in "$duration" "$period" "$warmup" "$tolerance"; do
  [[ "$n" =~ ^[0-9]+(\.[0-9]+)?$ ]] || { echo "tools/soak.sh: $n is not a number of seconds or percent" >&2; exit 2; }
done
awk -v p="$period" 'BEGIN { exit !(p > 0) }' || { echo "tools/soak.sh: --period must be above 0" >&2; exit 2; }
awk -v d="$duration" -v w="$warmup" -v p="$period" 'BEGIN { exit !(w + 2 * p < d) }' || { echo "tools/soak.sh: --warmup $warmup leaves no samples in --duration $duration" >&2; exit 2; }
[ -f "$manifest" ] || { echo "tools/soak.sh: no manifest $manifest" >&2; exit 2; }

if [ -z "${OMAV:-}" ]; then
  cargo build --release -p omav
  OMAV=target/release/omav
fi
out=${out:-$(mktemp -d "${TMPDIR:-/tmp}/omav-soak.XXXXXX")}
mkdir -p "$out"
ns="soak$$"

"$OMAV" up --manifest "$manifest" --duration "$duration" --namespace "$ns" --json >"$out/up.json" 2>"$out/up.err" &
up=$!
# Whatever ends this script ends the set it started.
trap 'kill $up 2>/dev/null || true' EXIT INT TERM

echo "t_s,pid,process,rss_kb,rss_anon_kb" >"$out/rss.csv"
t0=$(date +%s.%N)
# The supervisor (omav up) and its children, the set's `omav service NAME ...` (only those:
# a scan of every process on the machine each period would load the set it measures).
sample() {
  local t pid name rss
  t=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
  for pid in "$up" $(pgrep -P "$up"); do
    if [ "$pid" = "$up" ]; then
      name=supervisor
    else
      name=$({ tr '\0' ' ' <"/proc/$pid/cmdline"; } 2>/dev/null | sed -nE 's/.* service ([a-z-]+) .*/\1/p')
      [ -n "$name" ] || continue
    fi
    rss=$({ awk '/^VmRSS:/ { r = $2 } /^RssAnon:/ { a = $2 } END { if (r != "") print r "," a }' <"/proc/$pid/status"; } 2>/dev/null) || continue
    [ -n "$rss" ] && echo "$t,$pid,$name,$rss" >>"$out/rss.csv"
  done
}
while kill -0 "$up" 2>/dev/null; do
  sample
  sleep "$period"
done
set +e
wait "$up"
rc=$?
set -e

# Per process: RSS at its first sample past the warm-up, at its last before the run's end
# (a process that is ending frees memory: not the steady state), and the change.
awk -F, -v w="$warmup" -v tol="$tolerance" -v end="$(awk -v d="$duration" -v p="$period" 'BEGIN { print d - p }')" '
  NR > 1 && $1 >= w && $1 <= end {
    k = $3 " (pid " $2 ")"
    if (!(k in first)) { first[k] = $4; ft[k] = $1; order[++n] = k }
    last[k] = $4; lt[k] = $1
  }
  END {
    bad = 0
    for (i = 1; i <= n; i++) {
      k = order[i]; c = 100 * (last[k] - first[k]) / first[k]
      flag = (c > tol || c < -tol) ? "  OUTSIDE" : ""
      if (flag != "") bad = 1
      printf "%-36s rss %8d kB at %ss -> %8d kB at %ss: %+.2f %%%s\n", k, first[k], ft[k], last[k], lt[k], c, flag
    }
    if (n == 0) { print "no samples past the warm-up"; bad = 1 }
    exit bad
  }' "$out/rss.csv" >"$out/summary.txt" && flat=1 || flat=0

# Every service of the manifest and the supervisor were sampled (a pattern that stopped
# matching would otherwise pass with nothing measured).
expected=$(( $(grep -c '^\[\[service\]\]' "$manifest") + 1 ))
seen=$(awk -F, 'NR > 1 && !($3 in n) { n[$3] = 1; c++ } END { print c + 0 }' "$out/rss.csv")
[ "$seen" = "$expected" ] || { echo "sampled $seen processes of the $expected expected" >>"$out/summary.txt"; flat=0; }

restarts=$(python3 -c "import json,sys; v=json.load(open(sys.argv[1])); print(sum(h['restarts'] for h in v['health']))" "$out/up.json" 2>/dev/null || echo "?")
misses=$(python3 -c "import json,sys; v=json.load(open(sys.argv[1])); print(v.get('deadline_misses', '?'))" "$out/up.json" 2>/dev/null || echo "?")
{
  echo "soak: $manifest, $duration s, omav up exit $rc, restarts $restarts, deadline misses $misses"
  echo "RSS (tolerance ±$tolerance %, from $warmup s in):"
} | cat - "$out/summary.txt" >"$out/summary.tmp" && mv "$out/summary.tmp" "$out/summary.txt"
cat "$out/summary.txt"
echo "files: $out"
[ "$rc" = 0 ] && [ "$restarts" = 0 ] && [ "$flat" = 1 ]
