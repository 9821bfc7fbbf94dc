# The tests' S3-compatible server as a process of its own (sourced by .ci/run): moto's standalone server
# (`python -m moto.server`, from the test extra's moto[s3] and flask; nothing downloaded) on a free port
# of 127.0.0.1. start_s3_server exports VOLSURF_TEST_S3_ENDPOINT, which tests/object_store.py reads;
# stop_s3_server stops it (.ci/run calls it from its EXIT trap).
#   PYTHON=.venv/bin/python; start_s3_server; ...; stop_s3_server

S3_SERVER_PID=""
S3_SERVER_LOG="${S3_SERVER_LOG:-${TMPDIR:-/tmp}/volsurf-ci-s3-server.log}"

start_s3_server() {
  local py="${PYTHON:-python3}" port tries waited
  for tries in 1 2 3; do
    # a port free now; another process may take it before moto binds it, so a server that dies is retried
    port="$("$py" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
    "$py" -m moto.server -H 127.0.0.1 -p "$port" >"$S3_SERVER_LOG" 2>&1 &
    S3_SERVER_PID=$!
    for waited in $(seq 1 100); do
      if ! kill -0 "$S3_SERVER_PID" 2>/dev/null; then
        break
      fi
      if "$py" -c 'import sys, urllib.request as u; u.build_opener(u.ProxyHandler({})).open(sys.argv[1], timeout=1)' \
        "http://127.0.0.1:$port" >/dev/null 2>&1; then
        export VOLSURF_TEST_S3_ENDPOINT="http://127.0.0.1:$port"
        echo "S3 server (moto, pid $S3_SERVER_PID) at $VOLSURF_TEST_S3_ENDPOINT" >&2
        return 0
      fi
      sleep 0.2
    done
    stop_s3_server
  done
  echo "error: moto's S3 server did not start (log: $S3_SERVER_LOG); install the test extra: pip install -e '.[s3,test]'" >&2
  return 1
}

stop_s3_server() {
  if [ -n "$S3_SERVER_PID" ]; then
    kill "$S3_SERVER_PID" 2>/dev/null || true
    wait "$S3_SERVER_PID" 2>/dev/null || true
    S3_SERVER_PID=""
  fi
  unset VOLSURF_TEST_S3_ENDPOINT
}
