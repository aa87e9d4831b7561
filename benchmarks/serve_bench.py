"""Requests per second and latency of `dvm serve` against `dvm estimate` called once per pair.

    python benchmarks/serve_bench.py [--requests 60] [--clients 1 4] [--cli-runs 3] [--workers 1]

Starts `dvm serve` on a free loopback port, waits until its estimator is loaded, then sends
the bundled examples' pairs (with their boxes and intrinsics, cycled) from each number of
concurrent clients, and reports requests/s and the p50 / p95 latency; then times `dvm
estimate` on the same pairs as a fresh process per pair (torch's import and the models'
load included, as a caller that shells out pays them). Prints a table and, with --json,
the numbers.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _pairs() -> list[dict]:
    rows = [json.loads(x) for x in (EXAMPLES / "pairs.jsonl").read_text().splitlines() if x.strip()]
    out = []
    for r in rows:
        fields = {}
        for k in ("K", "K_ref", "bbox", "ref_bbox"):
            v = r.get(k)
            if isinstance(v, str):  # a file beside the pairs file: the client sends its numbers
                v = json.loads((EXAMPLES / v).read_text())
            if v is not None:
                fields[k] = json.dumps(v)
        if r.get("prompt"):
            fields["prompt"] = r["prompt"]
        out.append({"id": r["id"], "ref": EXAMPLES / r["ref"], "query": EXAMPLES / r["query"],
                    "fields": fields, "row": r})  # fmt: skip
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_serve(pairs: list[dict], n: int, clients: list[int], workers: int) -> list[dict]:
    import httpx

    port = _free_port()
    cmd = [sys.executable, "-m", "dvmcli", "serve", "--port", str(port), "--workers", str(workers),
           "--queue", "64"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.perf_counter()
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).json()["status"] == "ok":
                    break
            except httpx.HTTPError:
                pass
            if time.perf_counter() - t0 > 180:
                raise RuntimeError("dvm serve did not start within 180 s")
            time.sleep(0.2)
        ready_s = time.perf_counter() - t0
        files = {p["id"]: {"ref": p["ref"].read_bytes(), "query": p["query"].read_bytes()} for p in pairs}

        def one(i: int) -> float:
            p = pairs[i % len(pairs)]
            t = time.perf_counter()
            upload = {k: (k + ".png", v) for k, v in files[p["id"]].items()}
            r = httpx.post(f"{url}/v1/estimate", files=upload, data=p["fields"], timeout=120)
            r.raise_for_status()
            return time.perf_counter() - t

        for i in range(len(pairs) * workers):  # warm every worker's first call
            one(i)
        out = []
        for c in clients:
            t = time.perf_counter()
            with ThreadPoolExecutor(c) as pool:
                lat = np.array(list(pool.map(one, range(n))))
            wall = time.perf_counter() - t
            out.append({"what": f"dvm serve, {c} client(s)", "requests": n, "per_s": n / wall,
                        "p50_ms": 1e3 * float(np.median(lat)), "p95_ms": 1e3 * float(np.percentile(lat, 95)),
                        "ready_s": ready_s})  # fmt: skip
        return out
    finally:
        proc.terminate()
        proc.wait(30)


def bench_cli(pairs: list[dict], runs: int) -> dict:
    lat = []
    for i in range(runs):
        p = pairs[i % len(pairs)]
        r = p["row"]
        cmd = [sys.executable, "-m", "dvmcli", "estimate", str(p["ref"]), str(p["query"]), "--no-timings"]
        for key, flag in (("K", "--K"), ("K_ref", "--K-ref")):
            if isinstance(r.get(key), str):
                cmd += [flag, str(EXAMPLES / r[key])]
            elif r.get(key) is not None:
                K = r[key]
                cmd += [flag, f"{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]}"]
        if r.get("prompt"):
            cmd += ["--prompt", r["prompt"]]
        for key, flag in (("bbox", "--bbox"), ("ref_bbox", "--ref-bbox")):
            if r.get(key) is not None:
                cmd += [flag, ",".join(str(v) for v in r[key])]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        lat.append(time.perf_counter() - t)
    lat = np.array(lat)
    return {"what": "dvm estimate, a process per pair", "requests": runs, "per_s": 1 / float(lat.mean()),
            "p50_ms": 1e3 * float(np.median(lat)), "p95_ms": 1e3 * float(np.percentile(lat, 95))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=60)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--cli-runs", type=int, default=4)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    pairs = _pairs()
    rows = bench_serve(pairs, args.requests, args.clients, args.workers) + [bench_cli(pairs, args.cli_runs)]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'':38s} {'req/s':>7s} {'p50 ms':>8s} {'p95 ms':>8s}")
    for r in rows:
        print(f"{r['what']:38s} {r['per_s']:7.2f} {r['p50_ms']:8.0f} {r['p95_ms']:8.0f}")
    if "ready_s" in rows[0]:
        print(f"(dvm serve took {rows[0]['ready_s']:.1f} s to load its estimator)")


if __name__ == "__main__":
    main()
