"""Reference models: COLMAP (binary or text) and Aachen v1.0's NVM_V3 + intrinsics lists.

NVM_V3 camera lines are `NAME FOCAL QW QX QY QZ CX CY CZ RADIAL 0`: rotation
world-to-camera, camera CENTER (not translation). Point lines are `X Y Z R G B N` and
N x `IMAGE_INDEX FEATURE_INDEX U V`, with U V measured from the image center. In COLMAP
(pixel origin at the corner of the first pixel) the image center is (w / 2, h / 2), so
x = U + w / 2, y = V + h / 2. Intrinsics come from a list with one line per image,
`NAME MODEL WIDTH HEIGHT PARAMS...` (Aachen's database_intrinsics.txt and
queries/*_with_intrinsics.txt).
"""

from __future__ import annotations

import argparse
import mmap
import struct
from pathlib import Path

import numpy as np
import pycolmap

from mgnet_hloc import logger
from mgnet_hloc.atomic import atomic_write_text  # noqa: F401 (the pipelines import it from here)


def camera_from_fields(fields: list[str], camera_id: int, where: str) -> pycolmap.Camera:
    """A pycolmap camera from `MODEL WIDTH HEIGHT PARAMS...` fields."""
    try:
        model, width, height = fields[0], int(fields[1]), int(fields[2])
        params = [float(p) for p in fields[3:]]
        camera = pycolmap.Camera(model=model, width=width, height=height, params=params, camera_id=camera_id)
    except (ValueError, IndexError, TypeError) as error:
        raise ValueError(f"{where}: bad camera `{' '.join(fields)}`: {error}") from None
    if not camera.verify_params():
        raise ValueError(f"{where}: camera model {model} does not take {len(params)} parameters")
    return camera


def read_intrinsics(path: Path) -> dict[str, pycolmap.Camera]:
    """`NAME MODEL WIDTH HEIGHT PARAMS...` lines -> {name: camera}, in file order."""
    cameras = {}
    for line_no, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 5:
            raise ValueError(f"{path}:{line_no}: expected NAME MODEL WIDTH HEIGHT PARAMS...")
        name = fields[0]
        if name in cameras:
            raise ValueError(f"{path}:{line_no}: image {name} listed twice")
        cameras[name] = camera_from_fields(fields[1:], len(cameras) + 1, f"{path}:{line_no}")
    return cameras


def format_intrinsics(cameras: dict[str, pycolmap.Camera]) -> str:
    """Inverse of `read_intrinsics`."""
    lines = []
    for name, cam in cameras.items():
        params = " ".join(f"{p:.10g}" for p in cam.params)
        lines.append(f"{name} {cam.model.name} {cam.width} {cam.height} {params}")
    return "\n".join(lines) + "\n"


def write_intrinsics(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """database_intrinsics.txt for the images of a reconstruction (sorted by name)."""
    images = sorted(reconstruction.images.values(), key=lambda im: im.name)
    cameras = {im.name: reconstruction.cameras[im.camera_id] for im in images}
    atomic_write_text(path, format_intrinsics(cameras))


def add_posed_image(
    reconstruction: pycolmap.Reconstruction,
    name: str,
    camera: pycolmap.Camera,
    cam_from_world: pycolmap.Rigid3d,
    keypoints: np.ndarray | None = None,
) -> int:
    """Add an image with its own camera (and trivial rig / frame); returns the image id."""
    image_id = max([0, *reconstruction.images, *reconstruction.cameras, *reconstruction.rigs]) + 1
    camera = pycolmap.Camera(camera.todict())
    camera.camera_id = image_id
    reconstruction.add_camera_with_trivial_rig(camera)
    keypoints = np.zeros((0, 2)) if keypoints is None else np.asarray(keypoints, np.float64)
    image = pycolmap.Image(name=name, keypoints=keypoints, camera_id=image_id, image_id=image_id)
    reconstruction.add_image_with_trivial_frame(image, cam_from_world)
    return image_id


def pose_from_center(qvec_wxyz: np.ndarray, center: np.ndarray) -> pycolmap.Rigid3d:
    """World-to-camera pose from an NVM quaternion (w, x, y, z) and a camera center."""
    q = np.asarray(qvec_wxyz, np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"invalid quaternion {q}")
    rotation = pycolmap.Rotation3d(np.r_[q[1:], q[0]] / norm)
    return pycolmap.Rigid3d(rotation, -rotation.matrix() @ np.asarray(center, np.float64))


def _nvm_lines(path: Path):
    """Non-empty lines of an NVM file, with their line numbers."""
    with open(path) as f:
        for line_no, line in enumerate(f, 1):
            if line.strip():
                yield line_no, line.split()


def read_nvm(nvm_path: Path, intrinsics_path: Path, skip_points: bool = False) -> pycolmap.Reconstruction:
    """An NVM_V3 model + its intrinsics list -> a pycolmap Reconstruction.

    Each image gets its own camera from the intrinsics list (the NVM focal and radial
    term are not used). Points keep the NVM feature indices as point2D indices (slots
    of unobserved features hold (0, 0)); a feature seen by a second point is dropped
    from that point, since in COLMAP as in NVM a feature belongs to at most one point.
    """
    nvm_path, intrinsics_path = Path(nvm_path), Path(intrinsics_path)
    cameras = read_intrinsics(intrinsics_path)
    lines = _nvm_lines(nvm_path)
    line_no = 0
    try:
        line_no, fields = next(lines)
        if fields[0] != "NVM_V3":
            raise ValueError(f"{nvm_path}:{line_no}: expected the header NVM_V3")
        line_no, fields = next(lines)
        num_images = int(fields[0])
        image_rows = []
        for _ in range(num_images):
            line_no, fields = next(lines)
            if len(fields) < 9:
                raise ValueError(f"{nvm_path}:{line_no}: expected NAME FOCAL QW QX QY QZ CX CY CZ ...")
            name = fields[0]
            if name not in cameras:
                raise ValueError(f"{nvm_path}:{line_no}: image {name} not in {intrinsics_path}")
            image_rows.append((name, np.array(fields[2:9], np.float64), line_no))
        point_rows = []
        line = next(lines, None)
        if line is None:
            raise ValueError(
                f"{nvm_path}: file ends after the {num_images} cameras, before the point count "
                "(a model without points has a line `0`): the file is truncated"
            )
        line_no, fields = line
        num_points = 0 if skip_points else int(fields[0])
        for _ in range(num_points):
            line_no, fields = next(lines)
            if len(fields) < 7:
                raise ValueError(f"{nvm_path}:{line_no}: expected X Y Z R G B N and N observations")
            num_obs = int(fields[6])
            obs = np.array(fields[7 : 7 + 4 * num_obs], np.float64).reshape(-1, 4)
            if len(obs) != num_obs:
                raise ValueError(f"{nvm_path}:{line_no}: point has fewer than {num_obs} observations")
            point_rows.append((np.array(fields[:3], np.float64), np.array(fields[3:6], np.float64), obs, line_no))
    except StopIteration:
        raise ValueError(f"{nvm_path}: file ends early (after line {line_no}): the file is truncated") from None
    except ValueError as error:
        if str(error).startswith(str(nvm_path)):
            raise
        raise ValueError(f"{nvm_path}:{line_no}: {error}") from None

    # Keypoints per image: NVM feature index -> image-center U V.
    keypoints = [dict() for _ in image_rows]
    for _, _, obs, line_no in point_rows:
        for img_idx, feat_idx, u, v in obs:
            img_idx = int(img_idx)
            if not 0 <= img_idx < len(image_rows):
                raise ValueError(f"{nvm_path}:{line_no}: image index {img_idx} out of range")
            keypoints[img_idx].setdefault(int(feat_idx), (u, v))

    reconstruction = pycolmap.Reconstruction()
    for (name, values, line_no), kps in zip(image_rows, keypoints):
        cam = cameras[name]
        xy = np.zeros((max(kps) + 1 if kps else 0, 2))
        for idx, (u, v) in kps.items():
            xy[idx] = (u + cam.width / 2, v + cam.height / 2)
        try:
            pose = pose_from_center(values[:4], values[4:7])
        except ValueError as error:
            raise ValueError(f"{nvm_path}:{line_no}: image {name}: {error}") from None
        add_posed_image(reconstruction, name, cam, pose, xy)

    dropped = 0
    used = set()
    for xyz, rgb, obs, _ in point_rows:
        track = pycolmap.Track()
        for img_idx, feat_idx, _, _ in obs:
            key = (int(img_idx) + 1, int(feat_idx))
            if key in used:
                dropped += 1
                continue
            used.add(key)
            track.add_element(*key)
        if track.length() > 0:
            reconstruction.add_point3D(xyz, track, rgb.astype(np.uint8))
    if dropped:
        logger.warning("%s: dropped %d observations of features already in another point.", nvm_path, dropped)
    logger.info(
        "Read %d images and %d points from %s.",
        reconstruction.num_images(),
        reconstruction.num_points3D(),
        nvm_path,
    )
    return reconstruction


def radial_for_nvm(camera: pycolmap.Camera) -> float:
    """First-order VisualSFM radial term from COLMAP's k1 (r ~ -k1 / f^2); 0 without one."""
    if camera.model.name in ("SIMPLE_RADIAL", "RADIAL"):
        return 0.0 - float(camera.params[3]) / camera.mean_focal_length() ** 2  # no "-0"
    return 0.0


def write_nvm(reconstruction: pycolmap.Reconstruction, nvm_path: Path) -> None:
    """A pycolmap Reconstruction -> NVM_V3 (posed images sorted by name, all points)."""
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: im.name)
    index = {im.image_id: i for i, im in enumerate(images)}
    lines = ["NVM_V3", "", str(len(images))]
    for im in images:
        cam = reconstruction.cameras[im.camera_id]
        pose = im.cam_from_world()
        x, y, z, w = pose.rotation.quat
        c = im.projection_center()
        lines.append(
            f"{im.name} {cam.mean_focal_length():.10g} {w:.17g} {x:.17g} {y:.17g} {z:.17g} "
            f"{c[0]:.17g} {c[1]:.17g} {c[2]:.17g} {radial_for_nvm(cam):.10g} 0"
        )
    lines += ["", str(reconstruction.num_points3D())]
    for point in reconstruction.points3D.values():
        obs = []
        for el in point.track.elements:
            if el.image_id not in index:
                continue
            im = reconstruction.images[el.image_id]
            cam = reconstruction.cameras[im.camera_id]
            u, v = im.points2D[el.point2D_idx].xy - (cam.width / 2, cam.height / 2)
            obs.append(f"{index[el.image_id]} {el.point2D_idx} {u:.10g} {v:.10g}")
        r, g, b = (int(c) for c in point.color)
        x, y, z = point.xyz
        lines.append(f"{x:.17g} {y:.17g} {z:.17g} {r} {g} {b} {len(obs)} " + " ".join(obs))
    lines += ["", "0", ""]  # no PLY section
    atomic_write_text(nvm_path, "\n".join(lines))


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


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--input", type=Path, required=True, help=".nvm file or COLMAP model folder")
    parser.add_argument("--output", type=Path, required=True, help=".nvm file or COLMAP model folder")
    parser.add_argument("--intrinsics", type=Path, help="NAME MODEL W H PARAMS... list")
    parser.add_argument("--skip_points", action="store_true")
    main(**vars(parser.parse_args()))
