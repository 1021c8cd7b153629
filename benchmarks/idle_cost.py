"""What an idle gap before a frame costs its encode, in one thread, no daemon.

    python -m benchmarks.idle_cost [--frames 240] [--out results/idle_cost.json]

The encoder's CPU per frame at 30 fps is well above the same step run back to back
(results/pipeline.md).  This separates the causes: the workers' step on the same
frames after a gap spent asleep (as a daemon waits for its next frame), after the same
gap spent spinning (the core never idles), and straight after touching 32 MB (the data
caches evicted, no gap).  The waits take turns frame by frame, so the host's drift
falls on all alike.  Measured here (results/idle_cost.md): the cost grows with the gap
whether the thread sleeps or spins, and evicting the data caches does not raise it.  So
what the step loses over a gap is the core's state for its own code (instruction
caches, branch predictors, TLBs), which any other work in the gap displaces (the spin
loop, the kernel, the host's other tenants); not cold data, and not the daemon's work.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import profile_codec, warm_up
from surfpatch.daemon.encoding import encode_frame

from .pipeline import frame_messages, render  # the same frames as the pipeline benchmark

GAPS_MS = (0, 5, 15, 33, 66)


def spin(seconds):
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def interleaved_ms(messages, config, waits, rounds):
    """Mean thread CPU ms of the workers' step after each wait in ``waits`` (name ->
    callable), the waits taking turns frame by frame so that the machine's drift
    (other tenants of the host) falls on all of them alike."""
    cpu_s = {name: [] for name in waits}
    names = list(waits)
    for n in range(rounds * len(messages)):
        name = names[n % len(names)]
        waits[name]()
        started = time.thread_time()
        encode_frame(messages[(n // len(names)) % len(messages)], config)
        cpu_s[name].append(time.thread_time() - started)
    return {name: round(1e3 * float(np.mean(values)), 2) for name, values in cpu_s.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--rounds", type=int, default=4, help="times each frame is coded after each wait")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "idle_cost.json")
    args = parser.parse_args()
    warm_up()
    frames, fields = render(args.frames)
    messages = frame_messages(frames, fields, args.frames)
    config = profile_codec("compact", max_error_mm=1.0).get_config()
    junk = np.zeros(4_000_000)                       # 32 MB, beyond every cache

    def evict():
        junk[:] += 1

    for parts in messages[:40]:                    # this frame size's work arrays, first touched
        encode_frame(parts, config)
    waits = {"back to back": lambda: None, "after evicting 32 MB": evict}
    for gap in GAPS_MS[1:]:
        waits[f"asleep {gap}"] = lambda gap=gap: time.sleep(gap / 1e3)
        waits[f"spinning {gap}"] = lambda gap=gap: spin(gap / 1e3)
    means = interleaved_ms(messages, config, waits, args.rounds)
    rows = [{"gap_ms": gap, "asleep_ms": means.get(f"asleep {gap}", means["back to back"]),
             "spinning_ms": means.get(f"spinning {gap}", means["back to back"])} for gap in GAPS_MS]
    result = {"frames": args.frames, "rounds": args.rounds, "rows": rows,
              "after_evicting_32_mb_ms": means["after evicting 32 MB"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    lines = ["# What an idle gap costs a frame", "",
             f"`python -m benchmarks.idle_cost`: the encoder workers' step (compact 1 mm, 640 x 480 structured "
             f"light) in one thread, mean CPU ms over {args.frames} frames x {args.rounds} rounds after each kind of wait, "
             "the waits taking turns frame by frame.", "",
             "| gap before each frame ms | gap asleep | gap spinning |", "|---:|---:|---:|"]
    lines += [f"| {row['gap_ms']} | {row['asleep_ms']} | {row['spinning_ms']} |" for row in rows]
    lines += ["", f"Straight after touching 32 MB (data caches evicted, no gap): {result['after_evicting_32_mb_ms']} ms."]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
