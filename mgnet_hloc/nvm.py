"""Aachen v1.0's reference models: NVM_V3 files and their intrinsics lists, read into and
written from pycolmap Reconstructions.

NVM_V3 camera lines are `NAME FOCAL QW QX QY QZ CX CY CZ RADIAL 0`: rotation
world-to-camera, camera CENTER (not translation). Point lines are `X Y Z R G B N` and
N x `IMAGE_INDEX FEATURE_INDEX U V`, with U V measured from the image center. In COLMAP
(pixel origin at the corner of the first pixel) the image center is (w / 2, h / 2), so
x = U + w / 2, y = V + h / 2. Intrinsics come from a list with one line per image,
`NAME MODEL WIDTH HEIGHT PARAMS...` (Aachen's database_intrinsics.txt and
queries/*_with_intrinsics.txt).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from . import logger
from .atomic import atomic_write_text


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


class _NvmLines:
    """The non-empty lines of an NVM file, split into fields, and the number of the last
    one read (for error messages)."""

    def __init__(self, path: Path):
        self.path, self.line_no = path, 0
        self._lines = self._read(path)

    @staticmethod
    def _read(path: Path):
        with open(path) as f:
            for line_no, line in enumerate(f, 1):
                if line.strip():
                    yield line_no, line.split()

    def next(self) -> list[str]:
        """The next line's fields; StopIteration at the end of the file."""
        self.line_no, fields = next(self._lines)
        return fields

    def where(self) -> str:
        return f"{self.path}:{self.line_no}"


def read_nvm(nvm_path: Path, intrinsics_path: Path, skip_points: bool = False) -> pycolmap.Reconstruction:
    """An NVM_V3 model + its intrinsics list -> a pycolmap Reconstruction.

    Each image gets its own camera from the intrinsics list (the NVM focal and radial
    term are not used). Points keep the NVM feature indices as point2D indices (slots
    of unobserved features hold (0, 0)); a feature seen by a second point is dropped
    from that point, since in COLMAP as in NVM a feature belongs to at most one point.
    """
    nvm_path, intrinsics_path = Path(nvm_path), Path(intrinsics_path)
    cameras = read_intrinsics(intrinsics_path)
    image_rows, point_rows = _parse_nvm(nvm_path, intrinsics_path, cameras, skip_points)
    reconstruction = pycolmap.Reconstruction()
    _add_nvm_images(reconstruction, nvm_path, cameras, image_rows, _nvm_keypoints(nvm_path, image_rows, point_rows))
    _add_nvm_points(reconstruction, nvm_path, point_rows)
    logger.info(
        "Read %d images and %d points from %s.",
        reconstruction.num_images(),
        reconstruction.num_points3D(),
        nvm_path,
    )
    return reconstruction


def _parse_nvm(nvm_path: Path, intrinsics_path: Path, cameras: dict, skip_points: bool) -> tuple[list, list]:
    """(image rows (name, qvec + center, line), point rows (xyz, rgb, observations, line))
    of an NVM_V3 file; a ValueError names the file and the line."""
    lines = _NvmLines(nvm_path)
    try:
        if lines.next()[0] != "NVM_V3":
            raise ValueError(f"{lines.where()}: expected the header NVM_V3")
        image_rows = _nvm_image_rows(lines, intrinsics_path, cameras)
        point_rows = _nvm_point_rows(lines, len(image_rows), skip_points)
    except StopIteration:
        raise ValueError(f"{nvm_path}: file ends early (after line {lines.line_no}): the file is truncated") from None
    except ValueError as error:
        if str(error).startswith(str(nvm_path)):
            raise
        raise ValueError(f"{lines.where()}: {error}") from None
    return image_rows, point_rows


def _nvm_image_rows(lines: _NvmLines, intrinsics_path: Path, cameras: dict) -> list:
    """The camera count and the camera lines."""
    num_images = int(lines.next()[0])
    image_rows = []
    for _ in range(num_images):
        fields = lines.next()
        if len(fields) < 9:
            raise ValueError(f"{lines.where()}: expected NAME FOCAL QW QX QY QZ CX CY CZ ...")
        name = fields[0]
        if name not in cameras:
            raise ValueError(f"{lines.where()}: image {name} not in {intrinsics_path}")
        image_rows.append((name, np.array(fields[2:9], np.float64), lines.line_no))
    return image_rows


def _nvm_point_rows(lines: _NvmLines, num_images: int, skip_points: bool) -> list:
    """The point count and the point lines (none with skip_points)."""
    try:
        fields = lines.next()
    except StopIteration:
        raise ValueError(
            f"{lines.path}: file ends after the {num_images} cameras, before the point count "
            "(a model without points has a line `0`): the file is truncated"
        ) from None
    point_rows = []
    for _ in range(0 if skip_points else int(fields[0])):
        fields = lines.next()
        if len(fields) < 7:
            raise ValueError(f"{lines.where()}: expected X Y Z R G B N and N observations")
        num_obs = int(fields[6])
        obs = np.array(fields[7 : 7 + 4 * num_obs], np.float64).reshape(-1, 4)
        if len(obs) != num_obs:
            raise ValueError(f"{lines.where()}: point has fewer than {num_obs} observations")
        point_rows.append((np.array(fields[:3], np.float64), np.array(fields[3:6], np.float64), obs, lines.line_no))
    return point_rows


def _nvm_keypoints(nvm_path: Path, image_rows: list, point_rows: list) -> list[dict]:
    """Keypoints per image: NVM feature index -> image-center U V (the first point's)."""
    keypoints = [dict() for _ in image_rows]
    for _, _, obs, line_no in point_rows:
        for img_idx, feat_idx, u, v in obs:
            img_idx = int(img_idx)
            if not 0 <= img_idx < len(image_rows):
                raise ValueError(f"{nvm_path}:{line_no}: image index {img_idx} out of range")
            keypoints[img_idx].setdefault(int(feat_idx), (u, v))
    return keypoints


def _add_nvm_images(
    reconstruction: pycolmap.Reconstruction, nvm_path: Path, cameras: dict, image_rows: list, keypoints: list[dict]
) -> None:
    """Each image with its pose, its camera and its keypoints in COLMAP pixels."""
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


def _add_nvm_points(reconstruction: pycolmap.Reconstruction, nvm_path: Path, point_rows: list) -> None:
    """Each point with the observations of features that no earlier point holds."""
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
