#!/usr/bin/env bash
# Serve a run's recording with Rerun's web viewer on 127.0.0.1 and screenshot it with headless
# Chromium (Debian package `chromium`). The learner's recording goes first: its blueprint lays out the
# views. Look at the PNG: it should show the viewer with the
# training curves, routes, attention and gateway views of the blueprint. Needs `chromium` (Debian)
# and `pip install websocket-client` in .venv (scripts/cdp_screenshot.py waits in real time: the
# viewer compiles its WASM for ~20-40 s under the software rasteriser).
#
#   scripts/viewer_screenshot.sh runs/RUN [out.png]
set -euo pipefail
run=${1:?usage: $0 RUN_DIR [out.png]}
out=${2:-$run/viewer.png}
here=$(cd "$(dirname "$0")/.." && pwd)
rerun_bin=$("$here/.venv/bin/python" -c 'import rerun_cli, pathlib; print(pathlib.Path(rerun_cli.__file__).parent / "rerun")')
grpc=$("$here/.venv/bin/python" -c 'from common.wire.session import free_port; print(free_port())')
web=$("$here/.venv/bin/python" -c 'from common.wire.session import free_port; print(free_port())')
"$rerun_bin" --serve-web --bind 127.0.0.1 --port "$grpc" --web-viewer-port "$web" --hide-welcome-screen \
    "$run"/recording.rrd $(ls "$run"/recording.*.rrd "$run"/recording-*.rrd 2>/dev/null) > "$run/viewer-serve.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
for _ in $(seq 100); do
    (echo > /dev/tcp/127.0.0.1/"$web") 2>/dev/null && break
    sleep 0.2
done
url="http://127.0.0.1:$web/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A$grpc%2Fproxy"
echo "web viewer: $url"
"$here/.venv/bin/python" "$here/scripts/cdp_screenshot.py" "$url" "$out" --wait "${WAIT:-40}"
echo "screenshot: $out"
