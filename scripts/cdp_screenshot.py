"""Screenshot a page with headless Chromium after a real-time wait (the web viewer compiles WASM).

    python scripts/cdp_screenshot.py URL OUT.png [--wait 35]

Needs Debian's `chromium` and `pip install websocket-client`.
"""

from __future__ import annotations

import argparse
import base64
import json
import subprocess
import tempfile
import time
import urllib.request

import websocket  # websocket-client


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--wait", type=float, default=35.0)
    ap.add_argument("--port", type=int, default=9333)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:  # Chromium may still write it
        proc = subprocess.Popen(["chromium", "--headless=new", "--no-sandbox", "--use-gl=angle",
                                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1600,1000",
                                 f"--remote-debugging-port={args.port}", "--remote-debugging-address=127.0.0.1",
                                 f"--remote-allow-origins=http://127.0.0.1:{args.port}",
                                 f"--user-data-dir={profile}", args.url],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{args.port}/json"))
                    page = next(t for t in tabs if t["type"] == "page")
                    break
                except Exception:
                    time.sleep(0.2)
            time.sleep(args.wait)
            ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60,
                                             origin=f"http://127.0.0.1:{args.port}")
            ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
            while True:
                msg = json.loads(ws.recv())
                if msg.get("id") == 1:
                    break
            with open(args.out, "wb") as f:
                f.write(base64.b64decode(msg["result"]["data"]))
            ws.close()
        finally:
            proc.terminate()
            proc.wait(10)


if __name__ == "__main__":
    main()
