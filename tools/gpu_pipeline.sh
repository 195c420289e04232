#!/usr/bin/env bash
# Run a long GPU job across several device calls without restarting it at each call boundary:
#   bash tools/gpu_pipeline.sh DIR WAIT_S CHAIN [LOGDIR]
# The first call starts CHAIN (a bash command line) as ONE pipeline in its own process session
# (setsid), which the device machine lets run on between calls until the machine goes back (its
# README, "A fresh machine": a call's other leftover processes are killed, and every process of
# a user that is not root). Each call, the first included, then watches it for up to WAIT_S
# seconds, printing the newest LOGDIR/*.log's last line when it changes, and returns; the caller
# packs what exists so far into $OUT. Call again at once (the machine goes back after 30 s idle)
# while it says "still running". Exit status: the chain's, once it has finished (in this call or
# an earlier one); 0 while it runs; 1 when it stopped without a status (killed: the next call
# starts it again, so the chain must resume by itself, e.g. by step markers).
# The chain runs from snapshots under DIR of this tree (src/), of the installed wheels (site/,
# from SITE [/tmp/site]) and of the compilation cache (jaxcache/, from CACHE [/tmp/jaxcache]),
# because every later call copies the tree again, reinstalls /tmp/site and re-seeds /tmp/jaxcache
# under it: PYTHONPATH and JAX_COMPILATION_CACHE_DIR point there; the rest of the environment is
# the caller's. DIR/log is its output (DIR/../<name>.prev.log keeps a restarted chain's old one).
# The chain is identified by its command line (DIR/chain): another one in the same DIR starts
# anew once the first has finished (refused while it runs); RESTART=1 runs a finished one again.
# POLL_S [10]. Users: tools/gpu_r50k.sh (issue 6's 50k row), tools/gpu_ablation.sh PIPELINE=1
# (issue 7's rows). Tests: tests/test_gpu_r50k_script.py, tests/test_gpu_ablation_script.py.
set -o pipefail
P=${1:?usage: gpu_pipeline.sh DIR WAIT_S CHAIN [LOGDIR]}
WAIT_S=${2:?usage: gpu_pipeline.sh DIR WAIT_S CHAIN [LOGDIR]}
CHAIN=${3:?usage: gpu_pipeline.sh DIR WAIT_S CHAIN [LOGDIR]}
LOGDIR=${4:-$P}
SITE=${SITE:-/tmp/site} CACHE=${CACHE:-/tmp/jaxcache} POLL_S=${POLL_S:-10}
root=$(cd "$(dirname "$0")/.." && pwd)
P=$(realpath -m "$P") LOGDIR=$(realpath -m "$LOGDIR")  # the chain runs from elsewhere
case "$P/" in "$root"/*) echo "gpu_pipeline: DIR=$P is inside the tree it snapshots: give one outside $root"; exit 2 ;; esac
t0=$(date +%s)
for v in WAIT_S POLL_S; do
  [[ ${!v} =~ ^[0-9]+$ ]] || { echo "gpu_pipeline: $v=${!v}: must be a whole number"; exit 2; }
done
[ "$(id -u)" = 0 ] || echo "gpu_pipeline: warning: running as $(id -un), not root: the pipeline may not outlive this call"

alive() { [ -f "$P/pid" ] && kill -0 "$(cat "$P/pid")" 2>/dev/null; }

start() {  # snapshot the tree, the wheels and the cache; start the chain in its own session
  local keep=$P.jaxcache.keep  # a restarted chain keeps what it compiled / autotuned so far
  [ -f "$P/log" ] && mv "$P/log" "$(dirname "$P")/$(basename "$P").prev.log"
  rm -rf "$keep" && { [ -d "$P/jaxcache" ] && mv "$P/jaxcache" "$keep"; }
  rm -rf "$P" && mkdir -p "$P/src" "$P/jaxcache" || return 1
  # caches are left out (a test run may be writing its .jax_cache); tar's status 1 means a
  # file changed while read, which a snapshot of a tree in use may meet: only 2 is a failure
  tar cf - -C "$root" --warning=no-file-changed --exclude=./.whl --exclude=./.git --exclude=./.venv \
    --exclude=./.jax_cache --exclude=./.pytest_cache --exclude=./.ruff_cache --exclude=__pycache__ . | tar xf - -C "$P/src"
  local st=("${PIPESTATUS[@]}")
  if [ "${st[0]}" -gt 1 ] || [ "${st[1]}" -ne 0 ]; then
    echo "gpu_pipeline: the snapshot of $root failed (tar ${st[*]})"; return 1
  fi
  local pypath=$P/src
  if [ -d "$SITE" ]; then
    cp -a "$SITE" "$P/site" || { echo "gpu_pipeline: the copy of $SITE failed"; return 1; }
    pypath=$P/site:$P/src
  fi
  [ -d "$CACHE" ] && { cp -a "$CACHE/." "$P/jaxcache/" || return 1; }
  [ -d "$keep" ] && { cp -a "$keep/." "$P/jaxcache/" && rm -rf "$keep" || return 1; }
  printf '%s' "$CHAIN" > "$P/chain"
  PYTHONPATH=$pypath JAX_COMPILATION_CACHE_DIR=$P/jaxcache P=$P CHAIN=$CHAIN \
    setsid bash -c 'echo $$ > "$P/pid"; cd "$P/src" && (eval "$CHAIN"); echo $? > "$P/rc.tmp"; mv "$P/rc.tmp" "$P/rc"' \
    > "$P/log" 2>&1 < /dev/null &
  for _ in $(seq 50); do [ -s "$P/pid" ] && return 0; sleep 0.1; done
  echo "gpu_pipeline: the pipeline did not start (no pid in $P)"; return 1
}

same_chain() { [ -f "$P/chain" ] && [ "$(cat "$P/chain")" = "$CHAIN" ]; }
if alive && ! same_chain; then
  echo "gpu_pipeline: $P runs another chain (pid $(cat "$P/pid")): $(cat "$P/chain" 2>/dev/null)"
  echo "gpu_pipeline: refusing to start: $CHAIN"; exit 2
fi
why=""
[ -f "$P/rc" ] && ! same_chain && why="another chain finished here (rc=$(cat "$P/rc"))"
[ -f "$P/rc" ] && same_chain && [ -n "${RESTART:-}" ] && why="RESTART=1 (it finished with rc=$(cat "$P/rc"))"
if [ -n "$why" ]; then
  echo "gpu_pipeline: $why: starting this chain"
  start || exit 1
  echo "gpu_pipeline: pipeline started (pid $(cat "$P/pid")), log $P/log"
elif [ -f "$P/rc" ]; then
  echo "gpu_pipeline: the pipeline finished in an earlier call (rc=$(cat "$P/rc"))"
elif alive; then
  echo "gpu_pipeline: the pipeline is running (pid $(cat "$P/pid")): watching it"
else
  [ -d "$P" ] && echo "gpu_pipeline: the pipeline in $P stopped without an exit status: starting it again (finished steps are skipped)"
  mkdir -p "$(dirname "$P")"
  start || exit 1
  echo "gpu_pipeline: pipeline started (pid $(cat "$P/pid")), log $P/log"
fi

last=""  # the newest log's last line, printed when it changes (at most one per POLL_S)
while [ ! -f "$P/rc" ] && alive && [ $(( $(date +%s) - t0 )) -lt "$WAIT_S" ]; do
  sleep "$POLL_S"
  f=$(ls -t "$LOGDIR"/*.log "$P/log" 2>/dev/null | head -1)
  line=$( [ -n "$f" ] && tail -1 "$f" | cut -c1-200)
  [ -n "$line" ] && [ "$line" != "$last" ] && echo "[$(( $(date +%s) - t0 )) s] $(basename "$f"): $line"
  last=$line
done
[ -f "$P/rc" ] || alive || sleep 1  # the status file may land just after the process ends
echo "--- pipeline log (tail) ---"
tail -25 "$P/log"
if [ -f "$P/rc" ]; then
  rc=$(cat "$P/rc")
  echo "gpu_pipeline: finished rc=$rc"
  exit "$rc"
elif alive; then
  echo "gpu_pipeline: still running after $(( $(date +%s) - t0 )) s: call again at once (the machine goes back after 30 s idle)"
  exit 0
fi
echo "gpu_pipeline: the pipeline stopped without an exit status (killed?); a new call starts it again"
exit 1
