"""The ceiling to compare lisc with: a bare FastAPI websocket server, no plant, no database.

Each session is one asyncio task at 25 Hz on the same drift-free scheduler as lisc; each
tick it sends two ~200-byte JSON state messages and applies the newest input the client
sent (echoed as ``ack``). The lateness of every tick goes into the same histogram lisc
uses, read at ``GET /ticks``.

Run: python bench/load_bare.py --port 8100 --json orjson|json
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi import FastAPI, WebSocket, WebSocketDisconnect

from app.scheduler import FixedRateScheduler, TickStats


def make_app(codec: str) -> FastAPI:
    if codec == "orjson":
        import orjson

        def dumps(m):
            return orjson.dumps(m).decode()
        loads = orjson.loads
    else:
        dumps, loads = json.dumps, json.loads
    app = FastAPI()
    stats = TickStats()

    @app.get("/ticks")
    def ticks():
        return stats.snapshot()

    @app.websocket("/ws/{sid}")
    async def session(ws: WebSocket, sid: int):
        await ws.accept()
        held = {"axes": [0.0, 0.0], "seq": None}
        x = [0.0, 0.0, 0.0, 0.0]

        async def tick():
            sched = FixedRateScheduler(0.04)
            sched.start()
            k = 0
            while True:
                info = await sched.wait_async()
                stats.record(info)
                k += 1
                a = held["axes"]
                x[0] += 0.001 * a[0]
                x[1] += 0.001 * a[1]
                st = {"type": "state", "phase": "running", "countdown": 0, "t": k * 0.04,
                      "duration": 120.0, "run": 1, "n_runs": 6, "label": "Setting A",
                      "practice": False, "paused_for": [], "ack": held["seq"],
                      "x": [round(v, 4) for v in x]}
                await ws.send_text(dumps(st))
                await ws.send_text(dumps({"type": "view", "k": k, "vehicle": [x[2], x[3], 0.0],
                                          "tip": [x[0], x[1] - 2.56], "arm": [x[0], 0.0],
                                          "camera": [x[2], x[3], 60.0], "trail": k % 5}))

        task = asyncio.create_task(tick())
        try:
            while True:
                m = loads(await ws.receive_text())
                if m.get("type") == "input":
                    held["axes"], held["seq"] = m["axes"], m.get("seq")
                elif m.get("type") == "start":
                    pass
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            task.cancel()

    return app


def main() -> None:
    import uvicorn
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--json", choices=["orjson", "json"], default="orjson")
    a = ap.parse_args()
    uvicorn.run(make_app(a.json), host="127.0.0.1", port=a.port, log_level="warning",
                ws_per_message_deflate=False)


if __name__ == "__main__":
    main()
