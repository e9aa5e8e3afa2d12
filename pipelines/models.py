"""Reference models: COLMAP (binary or text) and Aachen v1.0's NVM_V3 + intrinsics lists
(read and written by mgnet_hloc.nvm, whose functions the pipelines import from here).
"""

from __future__ import annotations

import argparse
import mmap
import struct
import sys
from pathlib import Path

import pycolmap

from mgnet_hloc import logger
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.atomic import atomic_write_text  # noqa: F401 (the pipelines import it from here)
from mgnet_hloc.nvm import (  # noqa: F401 (the pipelines import them from here)
    add_posed_image,
    format_intrinsics,
    read_intrinsics,
    read_nvm,
    write_intrinsics,
    write_nvm,
)


# COLMAP binary records: fixed head (struct format), then a counted list of items of
# `item` bytes (the count is the head's last field; a name ends with a NUL byte).
CAMERA_HEAD = "<iiQQ"  # camera_id, model_id, width, height; then num_params doubles
IMAGE_HEAD = "<I4d3dI"  # image_id, qvec, tvec, camera_id; then name, then the points2D
POINT_HEAD = "<Q3d3BdQ"  # point3D_id, xyz, rgb, error, track length; then the track
FRAME_HEAD = "<II4d3dI"  # frame_id, rig_id, pose, number of data ids; then the data ids
ITEM_SIZES = {"points2D": 24, "track": 8, "data ids": 16}


def _num_params(model_id: int) -> int:
    create = getattr(pycolmap.Camera, "create_from_model_id", None) or pycolmap.Camera.create  # pycolmap < 3.13
    return len(create(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)


def check_binary_file(path: Path) -> int:
    """Walk the records of a COLMAP cameras / images / points3D / frames .bin file;
    ValueError naming the file and the record if it is cut short or has extra bytes
    (COLMAP itself would then read garbage, crash or hang). Returns the record count."""
    kind = path.name.split(".")[0]
    size = path.stat().st_size
    if size < 8:
        raise ValueError(f"{path}: {size} bytes, not even the record count: the file is truncated")
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        (num,) = struct.unpack_from("<Q", data, 0)
        pos, record = 8, 0

        def need(n: int, what: str):
            if pos + n > size:
                raise ValueError(
                    f"{path}: record {record + 1} of {num} ({what}) ends beyond the file's {size} "
                    "bytes: the file is truncated (copy or download it again)"
                )

        for record in range(num):
            head = {"cameras": CAMERA_HEAD, "images": IMAGE_HEAD, "points3D": POINT_HEAD, "frames": FRAME_HEAD}[kind]
            need(struct.calcsize(head), f"{kind} header")
            fields = struct.unpack_from(head, data, pos)
            pos += struct.calcsize(head)
            if kind == "cameras":
                try:
                    n, item = _num_params(fields[1]), 8
                except (ValueError, TypeError):
                    raise ValueError(
                        f"{path}: record {record + 1} of {num}: unknown camera model {fields[1]}: the file is corrupted"
                    ) from None
            elif kind == "images":
                end = data.find(b"\0", pos)
                if end < 0:
                    need(size - pos + 1, f"name of image {fields[0]}")
                pos = end + 1
                need(8, f"image {fields[0]}")
                (n,) = struct.unpack_from("<Q", data, pos)
                pos, item = pos + 8, ITEM_SIZES["points2D"]
            else:
                n, item = fields[-1], ITEM_SIZES["track" if kind == "points3D" else "data ids"]
            need(n * item, f"{kind} id {fields[0]}")
            pos += n * item
        if pos != size:
            raise ValueError(f"{path}: {size - pos} bytes after its {num} records: the file is corrupted")
    return num


def read_model(path: Path) -> pycolmap.Reconstruction:
    """A COLMAP model folder (binary or text) -> Reconstruction, with a clear error
    (binary files are checked record by record first, see check_binary_file)."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no COLMAP model folder at {path}")
    if (path / "images.bin").exists():
        for name in ("cameras.bin", "images.bin", "points3D.bin", "frames.bin"):
            if (path / name).exists():
                check_binary_file(path / name)
    try:
        return pycolmap.Reconstruction(path)
    except (ValueError, IndexError, MemoryError, RuntimeError) as error:
        raise ValueError(f"cannot read the COLMAP model in {path}: {error}") from None


def main(
    input: Path,
    output: Path,
    intrinsics: Path | None = None,
    skip_points: bool = False,
) -> pycolmap.Reconstruction:
    """Convert between NVM (a .nvm file, with `intrinsics`) and COLMAP (a folder).

    Writing NVM also writes the intrinsics list next to it when `intrinsics` is given.
    """
    input, output = Path(input), Path(output)
    if input.suffix.lower() == ".nvm":
        if intrinsics is None:
            raise ValueError(f"reading {input} needs the intrinsics list (--intrinsics)")
        reconstruction = read_nvm(input, intrinsics, skip_points=skip_points)
    else:
        reconstruction = read_model(input)
    if output.suffix.lower() == ".nvm":
        write_nvm(reconstruction, output)
        if intrinsics is not None and input.suffix.lower() != ".nvm":
            write_intrinsics(reconstruction, intrinsics)
    else:
        output.mkdir(parents=True, exist_ok=True)
        reconstruction.write(output)
    logger.info("Wrote %s:\n%s", output, reconstruction.summary())
    return reconstruction


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.models", main.__doc__)
    parser.add_argument("--input", type=Path, required=True, help=".nvm file or COLMAP model folder")
    parser.add_argument("--output", type=Path, required=True, help=".nvm file or COLMAP model folder")
    parser.add_argument("--intrinsics", type=Path, help="NAME MODEL W H PARAMS... list (with an .nvm)")
    parser.add_argument("--skip_points", action="store_true", help="the cameras and images only, no 3D points")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.models` with these arguments."""
    main(**vars(parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(cli())
