"""`surfpatch report`: the paper's sweep on your inputs, as figures and a web page."""

import sys

from surfpatch.codec.names import METHODS, TRANSFORMS

from .common import int_in, list_of, positive_mm


def register(commands):
    report = commands.add_parser(
        "report", help="rerun the paper's experiments on your inputs and write figures and a web page",
        description="Run the paper's sweep (every transform at every Q, sparse and densified) on each INPUT "
                    "with the same code as `surfpatch eval`, and write into DIR: rmse_vs_q.png, rate_vs_q.png, "
                    "error_<input>_<transform>_q<Q>.png at Q = 100 and 50, rate_distortion.png for the inputs that "
                    "are depth frames (the runs of `surfpatch bench`), results.json and index.html. "
                    "An input that cannot be read is reported and skipped.")
    report.add_argument("inputs", nargs="+", metavar="INPUTS", help="depth frames, grids, range grids or meshes")
    report.add_argument("--out", required=True, metavar="DIR", help="folder for the figures, results.json and "
                                                                     "index.html (made if missing)")
    report.add_argument("--q", type=list_of(int_in(1, 100, "Q"), what="Q"),
                        default=[5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100], metavar="Q,Q,...",
                        help="qualities (default 5,10,20,...,100)")
    report.add_argument("--transforms", type=list_of(str, TRANSFORMS, "transform"),
                        default=list(TRANSFORMS), metavar="T,T,...", help="default " + ",".join(TRANSFORMS))
    report.add_argument("--densify", type=int_in(0, 64, "--densify"), default=3, metavar="M",
                        help="new rows between planes for the densified runs (default 3; 0: none)")
    report.add_argument("--method", type=list_of(str, METHODS, "method"), default=list(METHODS),
                        metavar="M,M", help="densification methods (default " + ",".join(METHODS) + ")")
    report.add_argument("--plane-spacing", type=positive_mm, default=3.0, metavar="MM",
                        help="meshes: distance between encoded planes (default 3)")
    report.add_argument("--sample-spacing", type=positive_mm, default=0.25, metavar="MM",
                        help="meshes: distance along a plane (default 0.25)")
    report.add_argument("--fusion", metavar="FILE", default=None,
                        help="also draw the fused-scene figures (fusion.png: reconstruction error against bits per "
                             "frame) from FILE, what python -m benchmarks.fusion writes (results/fusion.json)")
    report.set_defaults(func=cmd_report)


def cmd_report(args):
    from surfpatch.report import run_report
    results = run_report(args.inputs, args.out, args.q, args.transforms, args.densify, args.method,
                         args.plane_spacing, args.sample_spacing, fusion=args.fusion)
    print(f"{args.out}/index.html: {len(results['inputs'])} inputs, {len(results['rows'])} runs, "
          f"{len(results['failures'])} failed", file=sys.stderr)
    return 0 if results["inputs"] else 2
