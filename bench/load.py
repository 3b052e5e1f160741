"""Load benchmark (issue 6): N concurrent headless subjects against one server. Prints figures.

Modes, each against a fresh server process on this machine, the client processes beside it:
  state       `lisc serve --no-viewer --state-every 1`: the loop, the database, a state
              message per tick to each subject (no 3D view)
  3d          `lisc serve --state-every 1` with each session's viser client connected and
              reading the scene updates (the subject page's embedded view, headless)
  bare-orjson bench/load_bare.py: a bare FastAPI websocket server, two ~200-byte messages
  bare-json   per tick per session, orjson or the stdlib json: the framework's ceiling

Per level: missed ticks (started > 1 period late, or skipped by a re-anchor), tick lateness
p50/p99/max (server side, every tick of every session in the window), input-to-state
latency p50/p99 (client side, seq → ack), server CPU (all its threads; 100 % = one core),
the clients' CPU and how long the server's event loop waited for a core (the clients run
beside it, by default at nice 10). A level passes with 0 missed ticks, p99 lateness < 5 ms
and at least 98 % of the ticks its sessions should have had.
The clients' subjects (``--subject``): ``replay`` (the default) sends, from each session's
25 Hz timer, the axes a virtual subject gave in an offline closed-loop drive (16 subjects'
100 s drives, recorded once per run; each session its own subject and starting tick);
``closed-loop`` runs a virtual subject per session on the states it is sent, as a person
would. The server's work is the same (the same messages, rate and sequence numbers); the
replay costs the clients 40 % less (150 sessions: 29-32 % of a core against 49-54 %), and
the clients share the server's cores.
Beside the levels a probe times a fixed piece of work every 0.25 s (bench/host_speed.py):
each window's probe median and its share of slow samples (> 1.5 x the run's fastest) are
printed, since this VM's speed changes by 2x in phases of seconds.

Several workers (issue 23 §6): ``--workers N --db postgresql`` runs the lisc modes on N
``lisc serve --worker`` processes sharing one PostgreSQL database (a throwaway durable
cluster of Debian's server, as the tests start; or ``--db postgresql://admin@host/db``, on
which a database is created per level and dropped after). The sessions go to the workers in
turn (what the proxy's hash does), or through nginx with ``--proxy``. Ticks, misses and the
lateness histogram are summed over the workers; server CPU is all workers' (and nginx's).

``--repeat R`` runs each level R times (with ``--order level``, interleaved with the other
modes); a level passes if every repeat did. At the end it prints each mode's knee (the most
sessions passed, every smaller level passed too) and the targets' ratios: lisc / bare-orjson
(issue 23 §1) and N workers / 1 (§6).

Run: .venv/bin/python bench/load.py [--duration 120] [--sessions 1,10,50,100,200,300]
         [--modes state,3d,bare-orjson,bare-json] [--procs 2] [--out bench-load.json]
         [--profile]   (py-spy, pip install -e '.[bench]': where the server's CPU goes)
         [--workers 2 --db postgresql [--proxy]] [--order level] [--repeat 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.scheduler import TickStats  # noqa: E402
from bench.host_speed import SLOW, SpeedProbe, slow_share  # noqa: E402

TOKEN = "load-bench-token-0123456789abcdef"
CLK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads) and its live children, in s.

    The children count because a server's SQLite inserts run in one
    (study/storage/sqlite_process.py): leaving it out would flatter the server."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    own = (int(f[11]) + int(f[12])) / CLK
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids += [int(k) for k in task.read_text().split()]
        except FileNotFoundError:
            pass
    return own + sum(cpu_seconds(k) for k in kids)


def core_wait_seconds(pid: int) -> float | None:
    """How long the process's main thread (a server's event loop) was ready to run but
    waited for a core, in s (``/proc/PID/schedstat``'s second field); None where the
    kernel does not keep it. It tells whether the clients on the same cores took the
    server's time."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[1]) / 1e9
    except (FileNotFoundError, IndexError, ValueError):
        return None


def http(url, body=None, token=TOKEN, timeout=30):
    req = urllib.request.Request(url, method="POST" if body is not None else "GET",
                                 data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {token}",
                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read())


def wait_up(url, proc, log, timeout=60):
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            urllib.request.urlopen(url, timeout=1)
            return
        except urllib.error.HTTPError:
            return
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError(Path(log).read_text())
            time.sleep(0.2)
    raise RuntimeError("server did not start")


class Database:
    """Where the lisc modes keep their study: a fresh SQLite file per level, or a fresh
    PostgreSQL database per level (a throwaway cluster, or one created on a given server)."""

    def __init__(self, db: str):
        self.kind, self.cluster, self.admin = db, None, None
        if db == "postgresql":
            from tests.pgcluster import PgCluster
            self.cluster = PgCluster(durable=True).start()
        elif db.startswith("postgresql://"):
            self.admin = db
        elif db != "sqlite":
            raise SystemExit("--db: expected sqlite, postgresql or postgresql://…")
        self.made = []

    def new(self, tmp: Path) -> str:
        if self.kind == "sqlite":
            return str(tmp / "lisc.db")
        if self.cluster is not None:
            return self.cluster.new_database()
        import uuid
        import psycopg
        from psycopg.conninfo import conninfo_to_dict, make_conninfo
        name = f"lisc_load_{uuid.uuid4().hex[:10]}"
        with psycopg.connect(self.admin, autocommit=True) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        self.made.append(name)
        return make_conninfo(**{**conninfo_to_dict(self.admin), "dbname": name})

    def close(self) -> None:
        if self.cluster is not None:
            self.cluster.stop()
        if self.made:
            import psycopg
            with psycopg.connect(self.admin, autocommit=True) as c:
                for name in self.made:
                    c.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


#: the recorded drives' subjects and length (--subject replay)
DRIVES, DRIVE_S = 16, 100.0


def record_drives(path: Path, subjects: int = DRIVES, seconds: float = DRIVE_S) -> Path:
    """Save (subjects, ticks, 2): the axes of virtual subjects (the load client's seeds,
    1000 + i) each driving the NC loop on the step course offline, as the client's
    closed-loop subject models the loop (study.simulation.pilot.simulate_run)."""
    from controllers import PAPER_PARAMS, published_controller_set
    from controllers.loop import COLUMNS
    from study.simulation.pilot import simulate_run
    from study.simulation.virtual_subject import SubjectTraits
    cs = published_controller_set()
    cols = [COLUMNS.index("axis_0"), COLUMNS.index("axis_1")]
    drives = [simulate_run("NC", "step", cs, PAPER_PARAMS, SubjectTraits(seed=1000 + i),
                           duration=seconds).samples[:, cols] for i in range(subjects)]
    np.save(path, np.stack(drives))
    return path


def start_server(mode, tmp: Path, duration: float, db: str | None = None,
                 worker: str | None = None, cpu: int | None = None):
    port = free_port()
    log = tmp / f"server-{mode}{'-' + worker if worker else ''}.log"
    env = {**os.environ, "LISC_TOKEN": TOKEN}
    if mode.startswith("bare"):
        args = [sys.executable, str(ROOT / "bench" / "load_bare.py"), "--port", str(port),
                "--json", mode.split("-")[1]]
        probe = f"http://127.0.0.1:{port}/ticks"
    else:
        study = tmp / "study.toml"
        study.write_text(f"name = \"load\"\nseed = 1\nfamiliarisation_s = 1.0\n"
                         f"run_s = {duration + 90:.0f}.0\n")
        args = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--db",
                db or str(tmp / "lisc.db"), "--study", str(study), "--countdown", "0.5",
                "--state-every", "1", "--viewer-port", str(free_port())]
        if worker:
            args += ["--worker", worker, "--forwarded-allow-ips", "127.0.0.1"]
        if mode == "state":
            args.append("--no-viewer")
        probe = f"http://127.0.0.1:{port}/login"
    fh = open(log, "w")
    pin = None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu}))
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT,
                            preexec_fn=pin)
    wait_up(probe, proc, log)
    return proc, port, fh


def ticks(mode, port):
    if mode.startswith("bare"):
        return http(f"http://127.0.0.1:{port}/ticks")
    return http(f"http://127.0.0.1:{port}/api/x/ticks")


def ticks_sum(mode, ports) -> dict:
    """The workers' tick counters and lateness histograms, summed (gc figures: the worst)."""
    snaps = [ticks(mode, p) for p in ports]
    out = dict(snaps[0])
    for k in ("ticks", "missed", "skipped", "gc_total_s", "view_frames_direct",
              "gc_frozen_counts"):
        if k in out:
            out[k] = sum(s.get(k, 0) for s in snaps)
    out["gc_max_s"] = max(s.get("gc_max_s", 0.0) for s in snaps)
    for key in ("hist", "gc_hist"):
        hist: dict = {}
        for s in snaps:
            for b, v in s.get(key, {}).items():
                hist[b] = hist.get(b, 0) + v
        out[key] = hist
    return out


def hist_diff(a, b, key: str = "hist") -> dict:
    out = {}
    for k, v in b.get(key, {}).items():
        d = v - a.get(key, {}).get(k, 0)
        if d:
            out[int(k)] = d
    return out


def top_frames(raw: Path, n: int = 15) -> list:
    """The ``n`` functions with the most samples in a py-spy ``--format raw`` profile (one
    collapsed stack and its count per line): ``(share of samples as leaf, inclusive share,
    function)``."""
    own, incl, total = {}, {}, 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        c = int(count)
        total += c
        frames = stack.split(";")
        own[frames[-1]] = own.get(frames[-1], 0) + c
        for f in set(frames):
            incl[f] = incl.get(f, 0) + c
    top = sorted(own, key=own.get, reverse=True)[:n]
    return [(own[f] / total, incl[f] / total, f) for f in top] if total else []


def run_level(mode: str, n: int, duration: float, procs: int, nice: int = 10,
              profile: bool = False, workers: int = 1, database: Database | None = None,
              proxy: bool = False, pin: bool = False, replay: Path | None = None) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"lisc-load-{mode}-{n}-"))
    bare = mode.startswith("bare")
    db = database.new(tmp) if database is not None and not bare else None
    # on PostgreSQL the lisc servers are workers, one too (what it costs is measured)
    several = not bare and db is not None and db.startswith("postgresql")
    # --pin: server i on core i (mod the cores), as `taskset -c i lisc serve …` would
    servers = [start_server(mode, tmp, duration, db, f"w{i}" if several else None,
                            i % os.cpu_count() if pin else None)
               for i in range(workers if several else 1)]
    proc, port, fh = servers[0]
    ports = [p for _, p, _ in servers]
    nginx = None
    if several and proxy:
        from tests.proxy import Nginx
        nginx = Nginx([f"127.0.0.1:{p}" for p in ports]).start()
    try:
        if bare:
            targets = [f"ws://127.0.0.1:{port}/ws/{i}" for i in range(n)]
        else:
            targets = []
            for i in range(n):
                s = http(f"http://127.0.0.1:{port}/api/x/studies/1/subjects",
                         {"code": f"L{i:04d}"})
                tok = s["link"].split("/")[-1]
                for step in ("consent", "instructions"):
                    http(f"http://127.0.0.1:{port}/api/s/{tok}/{step}", {}, token="")
                # the workers in turn, or nginx's hash of the token
                where = f"127.0.0.1:{nginx.port}" if nginx else \
                    f"127.0.0.1:{ports[i % len(ports)]}"
                targets.append(f"ws://{where}/ws/s/{tok}")
        per = max(1, procs)
        stagger = 0.01
        setup = 6.0 + stagger * n / per + (4.0 if mode == "3d" else 0.0) + 0.04 * n
        t_start = time.time() + setup
        t_end = t_start + duration
        clients = []
        for j in range(per):
            ids = list(range(j, n, per))
            if not ids:
                continue
            spec = {"mode": "bare" if mode.startswith("bare") else "lisc", "host": "127.0.0.1",
                    "ids": ids, "targets": [targets[i] for i in ids], "t_start": t_start,
                    "t_end": t_end, "stagger_s": stagger,
                    "replay": str(replay) if replay is not None else None}
            sp, op = tmp / f"spec{j}.json", tmp / f"out{j}.json"
            sp.write_text(json.dumps(spec))
            # The clients stand in for browsers on other machines: at a lower CPU priority
            # they load the server without taking its core when the two cores are full.
            clients.append((subprocess.Popen(["nice", "-n", str(nice), sys.executable,
                                              str(ROOT / "bench" / "load_client.py"),
                                              str(sp), str(op)], cwd=ROOT), op))
        time.sleep(max(0.0, t_start - time.time()))
        loops = [pr.pid for pr, _, _ in servers]
        pids = loops + ([nginx.proc.pid] if nginx else [])
        q0 = [core_wait_seconds(p) for p in loops]
        s0, c0 = ticks_sum(mode, ports), sum(cpu_seconds(p) for p in pids)
        cc0 = sum(cpu_seconds(c.pid) for c, _ in clients if c.poll() is None)
        w0 = time.time()
        spy = None
        if profile:
            # py-spy samples the server from outside (no change to its timing but the
            # sampling's own ~1 % of a core): where the window's CPU goes
            raw = tmp / "profile.raw"
            spy_log = open(tmp / "py-spy.log", "w")
            spy = subprocess.Popen([str(Path(sys.executable).with_name("py-spy")), "record",
                                    "--pid", str(proc.pid), "--duration",
                                    str(max(1, int(duration) - 2)), "--rate", "200",
                                    "--format", "raw", "--nonblocking", "--output", str(raw)],
                                   stdout=subprocess.DEVNULL, stderr=spy_log)
        time.sleep(max(0.0, t_end - time.time()))
        s1, c1 = ticks_sum(mode, ports), sum(cpu_seconds(p) for p in pids)
        q1 = [core_wait_seconds(p) for p in loops]
        cc1 = sum(cpu_seconds(c.pid) for c, _ in clients if c.poll() is None)
        window = time.time() - w0
        results = []
        for c, op in clients:
            c.wait(timeout=120)
            results.extend(json.loads(op.read_text()))
        if spy is not None:
            spy.wait(60)
            spy_log.close()
        health = None
        if not bare:
            healths = [http(f"http://127.0.0.1:{p}/api/x/health") for p in ports]
            health = {"writer": {k: (next((h["writer"][k] for h in healths
                                           if h["writer"][k]), None) if k == "error" else
                                     sum(h["writer"][k] for h in healths))
                                 for k in ("error", "pending_rows", "dropped_rows",
                                           "committed_rows")}}
    finally:
        if nginx is not None:
            nginx.stop()
        for pr, _, _ in servers:
            pr.terminate()
        for pr, _, f in servers:
            try:
                pr.wait(20)
            except subprocess.TimeoutExpired:
                pr.kill()
            f.close()
    h = hist_diff(s0, s1)
    gch = hist_diff(s0, s1, "gc_hist")
    lat = np.concatenate([np.asarray(r["lat"]) for r in results]) if results else np.zeros(0)
    top = max(h) if h else None
    out = {
        "mode": mode, "sessions": n, "window_s": round(window, 1), "window_t": [w0, w0 + window],
        "subject": "replay" if replay is not None else "closed-loop",
        "dir": str(tmp),     # the level's server logs, specs and (SQLite) database
        "workers": len(servers), "db": "sqlite" if db is None or not db.startswith(
            "postgresql") else "postgresql", "proxy": nginx is not None, "clients_nice": nice,
        "ticks": s1["ticks"] - s0["ticks"], "expected_ticks": int(round(n * 25 * window)),
        "missed": s1["missed"] - s0["missed"], "skipped": s1["skipped"] - s0["skipped"],
        "late_p50_ms": 1e3 * (TickStats.percentile(h, 0.50) or float("nan")),
        "late_p99_ms": 1e3 * (TickStats.percentile(h, 0.99) or float("nan")),
        "late_max_ms": (1e3 * (top + 1) * TickStats.BIN_S) if top is not None else float("nan"),
        "i2s_p50_ms": 1e3 * float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "i2s_p99_ms": 1e3 * float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "server_cpu_pct": 100 * (c1 - c0) / window,
        "clients_cpu_pct": 100 * (cc1 - cc0) / window,
        # the servers' event loops' wait for a core, the mean over the workers
        "loop_core_wait_pct": 100 * float(np.mean([b - a for a, b in zip(q0, q1)])) / window
        if None not in q0 + q1 else None,
        "sessions_running": sum(1 for r in results if r["reached_run"] or
                                mode.startswith("bare")),
        "errors": sorted({e for r in results for e in r["errors"]})[:5],
        # the window's collections (the cumulative max includes the start-up's)
        "gc_window_max_ms": (1e3 * (max(gch) + 1) * TickStats.BIN_S) if gch else 0.0,
        "gc_window_over_5ms": sum(c for b, c in gch.items() if (b + 1) * TickStats.BIN_S > 5e-3),
        "gc_window_count": sum(gch.values()),
        "gc_max_ms": 1e3 * s1.get("gc_max_s", 0.0),
        "gc_max_by_gen_ms": [round(1e3 * v, 1) for v in s1.get("gc_max_by_gen_s", [])],
        "gc_count_by_gen": s1.get("gc_count_by_gen"),
        "gc_frozen_at_most": s1.get("gc_frozen_at_most"), "gc_freezes": s1.get("gc_freezes"),
        # walks of the frozen heap in the window (each stops the loop for ~10 ms)
        "gc_frozen_counts": s1.get("gc_frozen_counts", 0) - s0.get("gc_frozen_counts", 0),
        "gc_ms_per_s": 1e3 * (s1.get("gc_total_s", 0.0) - s0.get("gc_total_s", 0.0)) / window,
        "viewer_MB_s": sum(r["viewer_bytes"] for r in results) / 1e6 / max(window, 1e-9),
        # what a 3d view is for: its poses arriving, 25 a second (client side, in the window)
        "view_poses_per_s": sum(r.get("viewer_poses", 0) for r in results) / max(n, 1)
        / max(window, 1e-9),
        "view_direct_per_s": (s1.get("view_frames_direct", 0) - s0.get("view_frames_direct", 0))
        / max(n, 1) / max(window, 1e-9),
    }
    if profile:
        out["profile_top"] = [[round(a, 4), round(b, 4), f] for a, b, f in
                              top_frames(tmp / "profile.raw")] \
            if (tmp / "profile.raw").exists() else []
        if not out["profile_top"]:
            # say why (py-spy's own first line), not an empty list
            said = (tmp / "py-spy.log").read_text(errors="replace").strip().splitlines()
            out["profile_error"] = said[0] if said else "py-spy wrote no profile"
    if health is not None:
        out["writer"] = {k: health["writer"][k] for k in ("error", "pending_rows",
                                                          "dropped_rows", "committed_rows")}
    out["pass"] = (out["missed"] == 0 and out["skipped"] == 0 and out["late_p99_ms"] < 5.0
                   and out["ticks"] >= 0.98 * out["expected_ticks"])
    return out


def fmt(r: dict) -> str:
    mode = r["mode"] + (f"×{r['workers']}" if r.get("workers", 1) > 1 else "")
    return (f"{mode:<12}{r['sessions']:>5}  ticks {r['ticks']:>7}/{r['expected_ticks']:<7}"
            f" missed {r['missed']:>5} skipped {r['skipped']:>5}  late p50 {r['late_p50_ms']:5.2f}"
            f" p99 {r['late_p99_ms']:6.2f} max {r['late_max_ms']:6.1f} ms  in→state p50"
            f" {r['i2s_p50_ms']:6.1f} p99 {r['i2s_p99_ms']:6.1f} ms  cpu srv"
            f" {r['server_cpu_pct']:4.0f}% cli {r['clients_cpu_pct']:4.0f}%"
            + (f" loop waits for a core {r['loop_core_wait_pct']:.1f}%"
               if r.get("loop_core_wait_pct") is not None else "")
            + (f" gc in window {r['gc_window_count']}, max {r['gc_window_max_ms']:.1f} ms"
               f" ({r['gc_window_over_5ms']} > 5 ms)" if r['mode'] in ('state', '3d') else "")
            + (f"  poses/s/view {r['view_poses_per_s']:.1f} (direct {r['view_direct_per_s']:.1f})"
               if r['mode'] == '3d' else "")
            + (f"  host probe p50 {r['host_probe_p50_ms']:.2f} ms, slow {100 * r['host_slow_share']:.0f} %"
               if r.get("host_probe_p50_ms") is not None else "")
            + f"  {'PASS' if r['pass'] else 'fail'}"
            + (f"  errors {r['errors']}" if r['errors'] else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="measured window per level, s")
    ap.add_argument("--sessions", default="1,10,50,100,200,300")
    ap.add_argument("--modes", default="state,3d,bare-orjson,bare-json")
    ap.add_argument("--procs", type=int, default=2, help="client processes per level")
    # 10: the clients stand in for other machines, so they should take no server time. At
    # 19 instead of 10, two workers' loops waited for a core 3.2-5.0 % of the time against
    # 4.6-5.0 % (175 sessions, 2026-12-24): within the spread, so the earlier figures'
    # setting stays. Each level's line prints that wait.
    ap.add_argument("--nice", type=int, default=10, help="the client processes' nice value")
    ap.add_argument("--subject", choices=["replay", "closed-loop"], default="replay",
                    help="the clients' subjects: recorded drives' axes (cheap), or a virtual "
                         "subject per session on the states it is sent")
    ap.add_argument("--stop-after", type=int, default=2,
                    help="stop a mode after this many failing levels in a row")
    ap.add_argument("--order", choices=["mode", "level"], default="mode",
                    help="mode: each mode's levels in turn; level: every mode at a level, "
                         "then the next level (the modes compared on the same minutes)")
    ap.add_argument("--pin", action="store_true",
                    help="pin server i to core i (mod the cores); the clients are not pinned")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each level this many times (a level passes if every one did)")
    ap.add_argument("--out", default=None, help="append the results as JSON lines")
    ap.add_argument("--profile", action="store_true",
                    help="sample the server with py-spy during each window and print the "
                         "functions with the most samples (pip install -e '.[bench]')")
    ap.add_argument("--workers", default="1",
                    help="lisc modes on this many `lisc serve --worker` processes, or a list "
                         "(1,2: each in turn, in one run; needs --db postgresql)")
    ap.add_argument("--db", default="sqlite",
                    help="sqlite (default), postgresql (a throwaway cluster) or "
                         "postgresql://admin@host/db (a database per level)")
    ap.add_argument("--proxy", action="store_true",
                    help="with --workers: the sessions go through nginx")
    a = ap.parse_args()
    if a.profile and not Path(sys.executable).with_name("py-spy").exists():
        ap.error(f"--profile: py-spy is not installed beside {sys.executable} "
                 f"(pip install -e '.[bench]')")
    counts = [int(v) for v in a.workers.split(",")]
    if max(counts) > 1 and a.db == "sqlite":
        ap.error("--workers: several workers share a PostgreSQL database: add --db postgresql")
    database = Database(a.db)
    try:
        _levels(a, counts, database)
    finally:
        database.close()


def _levels(a, counts, database) -> None:
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, window {a.duration:.0f} s per level, "
          f"{a.procs} client processes at nice {a.nice}, subjects: {a.subject}", flush=True)
    replay = None
    if a.subject == "replay":
        replay = record_drives(Path(tempfile.mkdtemp(prefix="lisc-load-drives-")) / "axes.npy")
    levels = [int(v) for v in a.sessions.split(",")]
    runs = [(w, m) for w in counts for m in a.modes.split(",") if w == 1 or not m.startswith("bare")]
    # --order level: every mode (and worker count) at a level, then the next level. The
    # machine's speed drifts over minutes; what is compared level by level sees one machine.
    # --repeat: each level again, interleaved the same way; a level passes if every repeat did.
    reps = range(a.repeat)
    plan = [(w, m, n) for n in levels for _ in reps for w, m in runs] if a.order == "level" \
        else [(w, m, n) for w, m in runs for n in levels for _ in reps]
    fails = {run: 0 for run in runs}
    passed: dict = {}
    results: list = []
    # The host's speed beside the levels (bench/host_speed.py): on a VM whose speed changes
    # by 2x in phases of seconds, a window's result depends on how much of it ran slow.
    host = SpeedProbe()
    host.start()
    for workers, mode, n in plan:
        if fails[workers, mode] >= a.stop_after:
            continue
        r = run_level(mode, n, a.duration, a.procs, a.nice, a.profile,
                      workers, database, a.proxy, a.pin, replay)
        x = host.window(*r["window_t"])
        r["host_probe_p50_ms"] = 1e3 * float(np.median(x)) if x.size else None
        r["host_slow_share"] = slow_share(x, host.fastest())   # nan for no samples
        results.append((r, x))
        print(fmt(r), flush=True)
        for own, incl, f in r.get("profile_top", []):
            print(f"    {100 * own:5.1f} % own {100 * incl:5.1f} % incl  {f}")
        if r.get("profile_error"):
            print(f"    no profile: {r['profile_error']}")
        if a.out:
            with open(a.out, "a") as f:
                f.write(json.dumps(r) + "\n")
        passed.setdefault((workers, mode, n), []).append(r["pass"])
        if len(passed[workers, mode, n]) == a.repeat:
            fails[workers, mode] = 0 if all(passed[workers, mode, n]) else \
                fails[workers, mode] + 1
    host.stop()
    for line in summary(passed, levels) + host_lines(results, host.fastest()):
        print(line)


def host_lines(results: list, fastest: float | None) -> list[str]:
    """Each window's slow share against the whole run's fastest probe (the shares printed
    level by level used the fastest seen until then)."""
    if fastest is None or not results:
        return []
    shares = [(r, slow_share(x, fastest)) for r, x in results]
    mostly = sum(1 for _, v in shares if v > 0.5)
    return [f"# host probe: fastest {1e3 * fastest:.2f} ms; windows more than half slow "
            f"(> {SLOW:g} x fastest): {mostly} of {len(shares)}; slow share per window: "
            + ", ".join(f"{r['mode']}{'x' + str(r['workers']) if r.get('workers', 1) > 1 else ''}"
                        f" {r['sessions']} {100 * v:.0f} %" for r, v in shares)]


def knee(passed: dict, run: tuple, levels) -> int:
    """The most sessions ``run`` passed at in every repeat, every smaller level passing too
    (0: not even the first)."""
    best = 0
    for n in sorted(levels):
        got = passed.get((*run, n))
        if not got or not all(got):
            break
        best = n
    return best


def summary(passed: dict, levels) -> list[str]:
    """The knees and the ratios the issue's targets are about (§1: lisc against the bare
    server; §6: several workers against one)."""
    runs = sorted({(w, m) for w, m, _ in passed})
    out = ["# passes up to (every repeat): " + ", ".join(
        f"{m}{'×' + str(w) if w > 1 else ''} {knee(passed, (w, m), levels)}" for w, m in runs)]
    bare = knee(passed, (1, "bare-orjson"), levels) if (1, "bare-orjson") in runs else None
    for w, m in runs:
        k = knee(passed, (w, m), levels)
        if bare and w == 1 and not m.startswith("bare"):
            out.append(f"# {m} / bare-orjson: {k} / {bare} = {k / bare:.2f}")
        one = knee(passed, (1, m), levels) if (1, m) in runs else None
        if w > 1 and one:
            out.append(f"# {m}, {w} workers / 1: {k} / {one} = {k / one:.2f}")
    return out

if __name__ == "__main__":
    main()
