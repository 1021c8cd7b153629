"""`surfpatch decode`: records to grids, meshes and points."""

import sys
from pathlib import Path

from surfpatch.codec.names import COMPACT_SUFFIX, OUTPUT_SUFFIXES, RECORD_SUFFIXES, TRANSFORMS

from .common import (STDIO, UsageError, add_densify_options, each, expand, int_in, positive_mm, read_stdin, targets,
                     write_to_stdout)

OUTPUT_FORMATS = tuple(suffix[1:] for suffix in OUTPUT_SUFFIXES)
RECORD_FILE_SUFFIXES = (COMPACT_SUFFIX, *RECORD_SUFFIXES)


def register(commands):
    decode = commands.add_parser(
        "decode", help="decode records, optionally densify, and write grids or meshes",
        description="Decode each RECORD and write OUTPUT by its extension: .npy (z in mm, NaN = invalid), "
                    ".npz (grid with spacing and pose), .png (uint16 mm, 0 = invalid), .ply/.obj "
                    "(mesh in mm, two triangles per valid cell) or .xyz (points in mm), in the input's own "
                    "coordinates when RECORD.json is present; .pcd (an organised point cloud in metres, "
                    "width x height, NaN = invalid), or .ply with --points (a point cloud in metres). A "
                    "pinhole frame (a record with a camera) is back-projected: its points and meshes are the "
                    "scene in the camera's optical frame (x right, y down, z forward), and its meshes leave "
                    "out triangles across depth edges. With several records or a folder, -o is a folder and "
                    "--format names the output type. RECORD - reads one record from stdin (a paper record then "
                    "needs --transform), and -o - writes the --format output to stdout.")
    decode.add_argument("records", nargs="+", metavar="RECORD",
                        help="a compact record, a paper record (.dft/.dct/.dwt or with its RECORD.json), "
                             "or a folder of them; - for stdin")
    decode.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                        help="file to write, its type by extension (.npy .npz .png .ply .obj .xyz .pcd); "
                             "a folder with several records; - for stdout (the type from --format)")
    decode.add_argument("--format", choices=OUTPUT_FORMATS, default="npz",
                        help="output type when -o is a folder (default npz)")
    decode.add_argument("--transform", choices=TRANSFORMS, default=None,
                        help="a paper record's transform (default: from RECORD.json, else the suffix)")
    decode.add_argument("--precision", type=int_in(0, 12, "precision"), default=4, metavar="N",
                        help="decimal places for .obj/.xyz output (default 4)")
    decode.add_argument("--points", action="store_true",
                        help=".ply: write the valid samples as a point cloud in metres, not a mesh")
    decode.add_argument("--max-edge-mm", type=positive_mm, default=None, metavar="MM",
                        help="meshes: leave out triangles with an edge longer than MM (default, for a pinhole "
                             "frame: 20 pixel footprints at the triangle's depth, 20 z / f, so no triangle spans "
                             "a depth edge; other grids keep every triangle)")
    add_densify_options(decode)
    decode.set_defaults(func=cmd_decode)


def cmd_decode(args):
    from surfpatch.codec import load_record
    to_stdout = args.output == STDIO
    output_type = args.format if to_stdout or Path(args.output).suffix == "" else Path(args.output).suffix.lower()[1:]
    if args.points and output_type != "ply":
        raise UsageError(f"--points writes a .ply point cloud; the output here is .{output_type}")
    if STDIO in args.records:
        if len(args.records) != 1:
            raise UsageError("decode -: stdin holds one record; give it alone")
        from surfpatch.codec import decode_record_text, record_text
        grid = decode_record_text(record_text(read_stdin(), "<stdin>", "input"), "<stdin>", args.transform)
        return _write_one(grid, "<stdin>", args, to_stdout, output_type)
    files, several = expand(args.records, RECORD_FILE_SUFFIXES, "records")
    if to_stdout:
        if several:
            raise UsageError("-o - writes one output; several records need a folder")
        return _write_one(load_record(files[0], args.transform), files[0], args, True, output_type)

    def decode_one(source, target):
        _write_decoded(load_record(source, args.transform), target, args, source)

    # k.spc and k.dct in one folder: name the outputs k.spc.npz and k.dct.npz instead.
    clash = len({path.stem for path in files}) < len(files)
    return each(targets(files, several, args.output,
                          lambda path: f"{path.name if clash else path.stem}.{args.format}"), decode_one)


def _write_one(grid, source, args, to_stdout, output_type):
    if not to_stdout:
        _write_decoded(grid, Path(args.output), args, source)
        return 0
    write_to_stdout(lambda path: _write_decoded(grid, path, args, source, shown="<stdout>"), f".{output_type}")
    return 0


def _write_decoded(grid, target, args, source=None, shown=None):
    from surfpatch.codec import densify, save_grid
    if args.densify:
        grid = densify(grid, args.densify, args.method)
    metric = args.points or Path(target).suffix.lower() == ".pcd"
    if metric and grid.camera is None:
        # Metres of a height field (x, y from the pitch), not a camera's back-projection.
        k1, k2 = grid.k1_mm, grid.k2_mm
        print(f"surfpatch: warning: {source or target}: no camera in the record: the cloud's x and y come from the "
              f"grid's pitch ({k1:g} x {k2:g} mm a sample), so a depth frame is not back-projected (encode it with "
              "--intrinsics)", file=sys.stderr)
    save_grid(grid, target, precision=args.precision, points=args.points, max_edge_mm=args.max_edge_mm)
    rows, cols = grid.shape
    print(f"{shown or target}: {rows} x {cols} grid, {int(grid.valid.sum())} valid samples", file=sys.stderr)
