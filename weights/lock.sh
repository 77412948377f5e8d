# Sourced by the fetch scripts (never run on its own): `fetch_lock CACHE_DIR` holds an
# exclusive lock on CACHE_DIR/.fetch.lock until the script exits, so fetches started at the
# same time (parallel test binaries, two `run`s) take turns; the later one then finds the
# files in place, checks their sha256 and downloads nothing. flock(1) where it exists
# (util-linux), else a lock directory whose owner's pid is checked (a dead owner's is taken).
fetch_lock() {
    local cache="$1"
    mkdir -p "$cache"
    # NAVAGENT_FETCH_LOCK=mkdir forces the fallback (tests check both).
    if [ "${NAVAGENT_FETCH_LOCK:-}" != mkdir ] && command -v flock >/dev/null 2>&1; then
        exec 9>"$cache/.fetch.lock"
        if ! flock -n 9; then
            echo "$(basename "$0"): waiting for another fetch to finish ($cache/.fetch.lock)" >&2
            flock 9
        fi
        return
    fi
    local dir="$cache/.fetch.lock.d" said=""
    until mkdir "$dir" 2>/dev/null; do
        local owner
        owner="$(cat "$dir/pid" 2>/dev/null || true)"
        if [ -n "$owner" ] && ! kill -0 "$owner" 2>/dev/null; then
            rm -rf "$dir"
            continue
        fi
        if [ -z "$said" ]; then
            echo "$(basename "$0"): waiting for another fetch to finish ($dir)" >&2
            said=1
        fi
        sleep 1
    done
    echo $$ >"$dir/pid"
    trap "rm -rf '$dir'" EXIT
}
