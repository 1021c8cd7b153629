"""`surfpatch encode`: inputs to records."""

import sys

from surfpatch.codec.names import COMPACT_SUFFIX, PROFILE_NAMES

from .common import (STDIO, Progress, UsageError, add_codec_option, add_codec_options, add_input_options,
                     add_recording_options, each, stdin_as_file, targets)


def register(commands):
    encode = commands.add_parser(
        "encode", help="encode depth frames, scans or meshes to ASCII records",
        description="Encode each INPUT to a record: the paper profile's ASCII text (Tables 1-3) or, with "
                    "--profile compact, an error-bounded compact record. Writes RECORD and RECORD.json, the "
                    "sidecar with the codec settings and the patch's pose. With several inputs or a folder, "
                    "-o is a folder and each record is named after its input (.dft/.dct/.dwt, or .spc for "
                    "compact); an input that fails is reported and the others are still encoded. INPUT - reads "
                    "one frame or grid from stdin (PNG, TIFF, .npy, .npz); -o - writes the record to stdout, "
                    "without a sidecar (a compact record's header carries its camera and pose).")
    encode.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="depth frame (.png/.tif, uint16 mm), grid (.npy/.npz), range-grid .ply, "
                             "mesh (.obj/.ply/.stl/.off), or a folder of them; - for stdin")
    encode.add_argument("-o", "--output", required=True, metavar="RECORD",
                        help="record file to write (suggested suffix: .dft, .dct, .dwt, or .spc for compact); "
                             "a folder with several inputs; - for stdout")
    encode.add_argument("--profile", choices=PROFILE_NAMES, default="paper",
                        help="paper: the paper's Tables 1-3 text (default); compact: an error-bounded, "
                             "entropy-coded record that is still ASCII (two lines: settings, base-91 payload)")
    add_codec_options(encode, compact=True)
    group = encode.add_argument_group("compact profile")
    for name in ("max-error", "relative-error", "effort"):
        add_codec_option(group, name)
    add_input_options(encode)
    add_recording_options(encode)
    encode.set_defaults(func=cmd_encode)


def _encoder_codec(args):
    """(codec, description) of the encode options, refusing options that would be
    silently ignored (the rule every front door shares: :func:`~surfpatch.codec.choose_codec`)."""
    from surfpatch.codec import choose_codec
    given = {"transform": args.transform, "q": args.q, "precision": args.precision, "max-error": args.max_error,
             "relative-error": args.relative_error, "effort": args.effort}
    codec, _, described = choose_codec(args.profile, given)
    return codec, described


def cmd_encode(args):
    if STDIO in args.inputs:
        import tempfile
        if len(args.inputs) != 1:
            raise UsageError("encode -: stdin holds one frame or grid; give it alone")
        with tempfile.TemporaryDirectory(prefix="surfpatch-") as scratch:
            args.inputs = [str(stdin_as_file(scratch))]
            return _encode(args)
    return _encode(args)


def _encode(args):
    from surfpatch.codec import save_record
    from surfpatch.sources import SourceOptions, open_source
    codec, settings = _encoder_codec(args)
    source = open_source(args.inputs, SourceOptions.of(args), command="encode")
    suffix = COMPACT_SUFFIX if args.profile == "compact" else f".{getattr(codec, 'transform', 'dct')}"
    if source.kind != "files":
        if args.output == STDIO:
            raise UsageError(f"-o - writes one record; a {source.kind}'s frames go into a folder")
        return _encode_stream(args, source, codec, settings, suffix)
    if args.output == STDIO:
        if source.several:
            raise UsageError("-o - writes one record; several inputs need a folder")
        grid = source.load(source.files[0])
        record = codec.encode(grid)
        placed = grid.camera is not None or tuple(grid.origin_mm) != (0.0, 0.0) or grid.pose.tolist() != \
            [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        if args.profile != "compact" and placed:
            print("surfpatch: warning: -o - writes no sidecar, so this paper record leaves its camera, origin and "
                  "pose behind (--profile compact carries them in its header)", file=sys.stderr)
        sys.stdout.write(record)
        sys.stdout.flush()
        return 0

    def encode_one(path, target):
        grid = source.load(path)
        record = codec.encode(grid)
        save_record(target, record, codec, source=path, origin_mm=grid.origin_mm, pose=grid.pose,
                    camera=grid.camera)
        rows, cols = grid.shape
        print(f"{target}: {len(record)} bytes, {rows} planes x {cols} samples, {settings}", file=sys.stderr)

    return each(targets(source.files, source.several, args.output, lambda path: path.stem + suffix), encode_one)


def _encode_stream(args, source, codec, settings, suffix):
    """Each frame of one recording (or other stream) to ``OUTPUT/<stem>_<index><suffix>``,
    in order."""
    from pathlib import Path

    from surfpatch.codec import save_record
    out = Path(args.output)
    with source:
        if out.exists() and not out.is_dir():
            raise UsageError(f"{out}: a {source.kind}'s frames go into a folder, and this is a file")
        count, progress = 0, Progress(f"encoding {source.what}", source.count)
        for frame in source.frames():
            grid = frame.load()
            out.mkdir(parents=True, exist_ok=True)          # once a frame has been read: nothing half-made
            target = out / f"{source.stem}_{frame.index:06d}{suffix}"
            save_record(target, codec.encode(grid), codec, source=f"{frame.name}@{frame.capture_ns}",
                        camera=grid.camera)
            count += 1
            progress.step()
        progress.close()
    skipped = source.skipped
    reasons = f"{sum(skipped.values())} messages skipped ({', '.join(sorted(skipped))})" if skipped else ""
    if source.damage:
        print(f"surfpatch: warning: {source.damage}", file=sys.stderr)
    if count == 0:                               # exit 0 for an empty result read as success in a script
        raise UsageError(f"{source.describe()}: no frame of {source.what} could be read"
                         + (f": {reasons}" if reasons else "") + "; nothing written")
    print(f"{out}: {count} records of {source.what}, {settings}" + (f"; {reasons}" if reasons else ""),
          file=sys.stderr)
    return 0
