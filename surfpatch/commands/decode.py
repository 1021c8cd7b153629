"""`surfpatch decode`: records to grids, meshes and points."""

import sys

from surfpatch.codec.names import COMPACT_SUFFIX, OUTPUT_SUFFIXES, RECORD_SUFFIXES, TRANSFORMS

from .common import add_densify_options, each, expand, int_in, targets

OUTPUT_FORMATS = tuple(suffix[1:] for suffix in OUTPUT_SUFFIXES)
RECORD_FILE_SUFFIXES = (COMPACT_SUFFIX, *RECORD_SUFFIXES)


def register(commands):
    decode = commands.add_parser(
        "decode", help="decode records, optionally densify, and write grids or meshes",
        description="Decode each RECORD and write OUTPUT by its extension: .npy (z in mm, NaN = invalid), "
                    ".npz (grid with spacing and pose), .png (uint16 mm, 0 = invalid), .ply/.obj "
                    "(mesh, two triangles per valid cell) or .xyz (points), in the input's own "
                    "coordinates when RECORD.json is present. With several records or a folder, -o is a "
                    "folder and --format names the output type.")
    decode.add_argument("records", nargs="+", metavar="RECORD",
                        help="a compact record, a paper record (.dft/.dct/.dwt or with its RECORD.json), "
                             "or a folder of them")
    decode.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                        help="file to write, its type by extension (.npy .npz .png .ply .obj .xyz); "
                             "a folder with several records")
    decode.add_argument("--format", choices=OUTPUT_FORMATS, default="npz",
                        help="output type when -o is a folder (default npz)")
    decode.add_argument("--transform", choices=TRANSFORMS, default=None,
                        help="a paper record's transform (default: from RECORD.json, else the suffix)")
    decode.add_argument("--precision", type=int_in(0, 12, "precision"), default=4, metavar="N",
                        help="decimal places for .obj/.xyz output (default 4)")
    add_densify_options(decode)
    decode.set_defaults(func=cmd_decode)


def cmd_decode(args):
    from surfpatch.codec import load_record
    files, several = expand(args.records, RECORD_FILE_SUFFIXES, "records")

    def decode_one(source, target):
        _write_decoded(load_record(source, args.transform), target, args)

    # k.spc and k.dct in one folder: name the outputs k.spc.npz and k.dct.npz instead.
    clash = len({path.stem for path in files}) < len(files)
    return each(targets(files, several, args.output,
                          lambda path: f"{path.name if clash else path.stem}.{args.format}"), decode_one)


def _write_decoded(grid, target, args):
    from surfpatch.codec import densify, save_grid
    if args.densify:
        grid = densify(grid, args.densify, args.method)
    save_grid(grid, target, precision=args.precision)
    rows, cols = grid.shape
    print(f"{target}: {rows} x {cols} grid, {int(grid.valid.sum())} valid samples", file=sys.stderr)
