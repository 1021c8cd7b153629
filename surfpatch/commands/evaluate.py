"""`surfpatch eval`: the paper's experiment on one input."""

import json

from .common import add_codec_options, add_densify_options, add_input_options, json_safe


def register(commands):
    evaluate = commands.add_parser(
        "eval", help="run the paper's experiment on one input and print the figures",
        description="The dense grid is INPUT (a mesh is resampled with rows every "
                    "plane-spacing/(M+1) mm); the sparse grid is every (M+1)-th row of it. Encode "
                    "the sparse grid, decode it, and with M > 0 densify it back; print bytes, errors "
                    "(mm), compression rates against OBJ and xyz text, and timings.")
    evaluate.add_argument("input", metavar="INPUT",
                          help="depth frame (.png/.tif, uint16 mm), grid (.npy/.npz), range-grid .ply or mesh")
    add_codec_options(evaluate)
    add_densify_options(evaluate)
    add_input_options(evaluate)
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.set_defaults(func=cmd_eval)


def cmd_eval(args):
    from surfpatch.codec import evaluate
    from surfpatch.sources import FileSource, SourceOptions
    dense = FileSource([args.input], SourceOptions.of(args, densify_m=args.densify)).load(args.input)
    result = evaluate(dense, args.transform, args.q, args.densify, args.method, args.precision)
    result = json_safe({"input": str(args.input), **result})
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        width = max(map(len, result))
        for key, value in result.items():
            shown = f"{value:.6g}" if isinstance(value, float) else "-" if value is None else value
            print(f"{key:<{width}}  {shown}")
    return 0
