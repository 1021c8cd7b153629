"""How long the daemons take to be READY, with numba's cache empty and full.

    python -m benchmarks.start_time            # writes results/start_time.{json,md}

For each daemon: READY (the JSON ``ready`` event) after spawning it with an empty
NUMBA_CACHE_DIR (cold: every kernel compiled), then again with that cache (warm), and
``surfpatch warm-up`` on an empty cache (what the units' ExecStartPre and ./run's set-up
pay once).  Each is the median of ``--repeat`` runs, each run in a fresh cache.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from surfpatch.daemon.process import DaemonProcess

ROOT = Path(__file__).resolve().parents[1]
DAEMONS = {"encoder": ["encoder", "--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:*"],
           "receiver": ["receiver", "--connect", "tcp://127.0.0.1:1"]}


def ready_s(args, cache, log):
    started = time.monotonic()
    daemon = DaemonProcess(args, log, env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    try:
        daemon.wait_for("ready", 600)
        return time.monotonic() - started
    finally:
        daemon.stop()


def warm_up_s(cache):
    started = time.monotonic()
    subprocess.run([sys.executable, "-m", "surfpatch", "warm-up"], check=True, capture_output=True,
                   env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    return time.monotonic() - started


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "start_time.json")
    args = parser.parse_args()
    runs = {"warm-up": [], **{f"{name} cold": [] for name in DAEMONS}, **{f"{name} warm": [] for name in DAEMONS}}
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as scratch:
            runs["warm-up"].append(warm_up_s(Path(scratch) / "numba"))
        for name, daemon_args in DAEMONS.items():
            with tempfile.TemporaryDirectory() as scratch:
                cache, log = Path(scratch) / "numba", Path(scratch) / f"{name}.log"
                runs[f"{name} cold"].append(ready_s(daemon_args, cache, log))
                runs[f"{name} warm"].append(ready_s(daemon_args, cache, log))
    result = {key: {"median_s": round(statistics.median(values), 2), "runs_s": [round(v, 2) for v in values]}
              for key, values in runs.items()}
    result["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0]}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    lines = ["# Start-up: READY with numba's cache empty and full", "",
             f"`python -m benchmarks.start_time --repeat {args.repeat}`: median seconds from spawning the daemon to "
             f"its `ready` event, {os.cpu_count()} cores, Python {sys.version.split()[0]}, each run in a fresh "
             "NUMBA_CACHE_DIR.", "", "| | median s | runs s |", "|---|---:|---|"]
    for key, values in result.items():
        if key != "machine":
            lines.append(f"| {key} | {values['median_s']:.2f} | {', '.join(f'{v:.2f}' for v in values['runs_s'])} |")
    lines += ["", "`warm-up` is `surfpatch warm-up` on an empty cache: what the systemd units' ExecStartPre and "
                  "`./run`'s set-up pay once, after which every start is the warm one."]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
