"""How big the core install is against the full one.

    python3 -m venv /tmp/core && /tmp/core/bin/pip install .          # the core install
    python3 -m venv /tmp/mesh && /tmp/mesh/bin/pip install '.[mesh]'  # and so on, one per extra
    python -m benchmarks.install_size --env core=/tmp/core --env '[mesh]=/tmp/mesh' ... --env '[test]=.venv'

Measures each environment's site-packages on disk, its distributions, and the largest
of them, and writes results/install_size.{json,md}.
"""

import argparse
import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def site_packages(venv):
    return next(Path(venv).glob("lib/python3*/site-packages"))


def size_bytes(path):
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def distributions(venv):
    """{name: bytes on disk} of each installed distribution, from its RECORD."""
    out = subprocess.run([str(Path(venv) / "bin" / "python"), "-c", """
import json, importlib.metadata as m, os
sizes = {}
for d in m.distributions():
    total = 0
    for f in d.files or []:
        p = d.locate_file(f)
        if os.path.isfile(p):
            total += os.path.getsize(p)
    sizes[d.metadata["Name"]] = total
print(json.dumps(sizes))
"""], capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def describe(venv):
    packages = distributions(venv)
    return {"venv": str(venv), "site_packages_bytes": size_bytes(site_packages(venv)), "distributions": len(packages),
            "largest": sorted(packages.items(), key=lambda item: -item[1])[:8],
            "has": {name: name in packages for name in ("open3d-cpu", "open3d", "matplotlib", "dash", "Flask")}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", action="append", required=True, metavar="LABEL=VENV",
                        help="an environment to measure, e.g. core=/tmp/core or '[mesh]=/tmp/mesh' (repeat; the "
                             "first is the core install, the last the full one)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "install_size.json")
    args = parser.parse_args()
    result = {label: describe(Path(venv)) for label, _, venv in (env.partition("=") for env in args.env)}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    labels = list(result)
    core, full = result[labels[0]], result[labels[-1]]
    lines = ["# What each install weighs", "",
             "`python -m benchmarks.install_size --env LABEL=VENV ...`: site-packages on disk, this machine "
             "(Python 3.11, x86-64 Linux), each environment a fresh venv with `pip install` of the project and "
             "the extra named (the last is `./run`'s, `[test]`: every extra and the test tools).", "",
             "| install | site-packages MB | distributions | open3d | matplotlib |", "|---|---:|---:|---|---|"]
    for label, entry in result.items():
        has = entry["has"]
        lines.append(f"| {label} | {entry['site_packages_bytes'] / 1e6:.0f} | {entry['distributions']} | "
                     f"{'yes' if has['open3d-cpu'] or has['open3d'] else 'no'} | {'yes' if has['matplotlib'] else 'no'} |")
    lines += ["", f"The core install is {core['site_packages_bytes'] / full['site_packages_bytes']:.0%} of the full "
                  "one. Its largest distributions: " + ", ".join(f"{name} {size / 1e6:.0f} MB"
                                                                  for name, size in core["largest"][:6]) + "."]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
