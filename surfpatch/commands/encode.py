"""`surfpatch encode`: inputs to records."""

import sys

from surfpatch.codec.names import COMPACT_SUFFIX, EFFORTS, INPUT_SUFFIXES, PROFILE_NAMES

from .common import (UsageError, add_codec_options, add_input_options, add_recording_options, each, expand, fraction,
                     load_input, non_negative_mm, open_recording, targets)


def register(commands):
    encode = commands.add_parser(
        "encode", help="encode depth frames, scans or meshes to ASCII records",
        description="Encode each INPUT to a record: the paper profile's ASCII text (Tables 1-3) or, with "
                    "--profile compact, an error-bounded compact record. Writes RECORD and RECORD.json, the "
                    "sidecar with the codec settings and the patch's pose. With several inputs or a folder, "
                    "-o is a folder and each record is named after its input (.dft/.dct/.dwt, or .spc for "
                    "compact); an input that fails is reported and the others are still encoded.")
    encode.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="depth frame (.png/.tif, uint16 mm), grid (.npy/.npz), range-grid .ply, "
                             "mesh (.obj/.ply/.stl/.off), or a folder of them")
    encode.add_argument("-o", "--output", required=True, metavar="RECORD",
                        help="record file to write (suggested suffix: .dft, .dct, .dwt, or .spc for compact); "
                             "a folder with several inputs")
    encode.add_argument("--profile", choices=PROFILE_NAMES, default="paper",
                        help="paper: the paper's Tables 1-3 text (default); compact: an error-bounded, "
                             "entropy-coded record that is still ASCII (two lines: settings, base-91 payload)")
    add_codec_options(encode, compact=True)
    group = encode.add_argument_group("compact profile")
    group.add_argument("--max-error", type=non_negative_mm, default=None, metavar="MM",
                       help="every valid sample decodes within MM of the input (default 0: lossless, "
                            "for integer-mm frames); the errors are centred on 0")
    group.add_argument("--relative-error", type=fraction, default=None, metavar="R",
                       help="...or within R * depth where that is larger: max(MM, R * z), the bound "
                            "time-of-flight and structured-light noise calls for (default 0)")
    group.add_argument("--effort", choices=EFFORTS, default=None,
                       help="fast: real-time, 2-5 ms a 640 x 480 frame (default); max: contexts learned "
                            "for each frame, records 2.9-14.9 %% smaller on the real frames benched, for 4-8 "
                            "times the encode time (10-18 ms). The record says which made it; decoding needs no "
                            "option")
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
    from surfpatch.bags import is_recording
    from surfpatch.codec import save_record
    codec, settings = _encoder_codec(args)
    if any(is_recording(path) for path in args.inputs):
        return _encode_recording(args, codec, settings)
    suffix = COMPACT_SUFFIX if args.profile == "compact" else f".{getattr(codec, 'transform', 'dct')}"
    files, several = expand(args.inputs, INPUT_SUFFIXES, "inputs")

    def encode_one(source, target):
        grid = load_input(args, source)
        record = codec.encode(grid)
        save_record(target, record, codec, source=source, origin_mm=grid.origin_mm, pose=grid.pose,
                    camera=grid.camera)
        rows, cols = grid.shape
        print(f"{target}: {len(record)} bytes, {rows} planes x {cols} samples, {settings}", file=sys.stderr)

    return each(targets(files, several, args.output, lambda path: path.stem + suffix), encode_one)


def _encode_recording(args, codec, settings):
    """Each frame of one recording to ``OUTPUT/<stem>_<index>.<suffix>``, in order."""
    from pathlib import Path

    from surfpatch.codec import save_record
    if len(args.inputs) != 1:
        raise UsageError("encode takes one recording at a time (a ROS bag, a ROS 2 bag folder or an .mcap file)")
    if args.intrinsics:
        raise UsageError("a recording's camera is its CameraInfo; --intrinsics is for depth images")
    source, out = Path(args.inputs[0]), Path(args.output)
    suffix = COMPACT_SUFFIX if args.profile == "compact" else f".{getattr(codec, 'transform', 'dct')}"
    with open_recording(args, source) as recording:
        if out.exists() and not out.is_dir():
            raise UsageError(f"{out}: a recording's frames go into a folder, and this is a file")
        count = 0
        for index, frame in enumerate(recording.frames()):
            grid = frame.grid(args.pitch)
            out.mkdir(parents=True, exist_ok=True)          # once a frame has been read: nothing half-made
            target = out / f"{source.stem}_{index:06d}{suffix}"
            save_record(target, codec.encode(grid), codec, source=f"{source}#{recording.topic}@{frame.capture_ns}",
                        camera=grid.camera)
            count += 1
        skipped = recording.skipped
    print(f"{out}: {count} records of {recording.topic}, {settings}"
          + (f"; {skipped.count} messages skipped ({', '.join(sorted(skipped.reasons))})" if skipped.count else ""),
          file=sys.stderr)
    return 0
