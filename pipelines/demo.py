"""A built-in synthetic scene in Aachen v1.0's layout with known ground truth.

Several textured planes at different depths and orientations (procedural textures: multi-
scale noise, shapes, text, so SIFT finds and matches features) are rendered by plane-
induced homographies, far planes first, into cameras on a path in front of them. Some views
are held out as day queries; night queries are rendered from nearby viewpoints and darkened
(pipelines.make_aachen_like). Deterministic for a given seed. The variant (`confs`, --conf;
pipelines.aachen's --demo_conf) is recorded in the scene's folder: a folder holding another
variant's scene is refused, not reused.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from mgnet_hloc import logger
from mgnet_hloc.training import night
from mgnet_hloc.atomic import atomic_write_text
from mgnet_hloc.cli import entry_point, make_parser

from .make_aachen_like import View, confs as layout_confs, write_layout

# what the reports of a run on this scene say about it
SYNTHETIC_NOTE = (
    "The scene is synthetic: pipelines.demo's built-in scene (textured planes rendered from "
    "known cameras, night queries darkened), not Aachen; its numbers check the pipeline, not accuracy on real photos."
)
confs = {
    # 10 database images, 3 day and 3 night queries, 512x384 (a few minutes end to end on
    # 2 CPU cores with the three matchers). Textures are tiles repeated 4 x 4 times (like a
    # facade's windows: look-alike features, so many wrong nearest neighbours); night
    # photos are taken up to 1 m from the day ones, in a darker, noisier night than
    # make_aachen_like's default. NN-ratio keeps ~12-34 2D-3D matches per night query here.
    "default": {
        "num_db": 10,
        "num_queries": 3,
        "width": 512,
        "height": 384,
        "focal": 420.0,
        "texture_repeat": 4,
        "night_offset": 1.0,
        "night": {**layout_confs["night"], "gain": 0.4, "noise": 8.0},
        "seed": 0,
    },
    # No repetition, night photos up to 0.8 m away in a milder night (every matcher saturates).
    "easy": {
        "num_db": 10,
        "num_queries": 3,
        "width": 512,
        "height": 384,
        "focal": 420.0,
        "night_offset": 0.8,
        "night": {**layout_confs["night"], "gain": 0.5, "noise": 6.0},
        "seed": 0,
    },
    # For tests: 5 database images, 2 + 2 queries, 320x240.
    "tiny": {
        "num_db": 5,
        "num_queries": 2,
        "width": 320,
        "height": 240,
        "focal": 260.0,
        "night_offset": 0.5,
        "night": layout_confs["night"],
        "seed": 0,
    },
}


@dataclass
class Plane:
    """A textured rectangle: corner `origin`, unit axes `u`, `v`, `size` (m) along them."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size: tuple[float, float]
    texture: np.ndarray  # (H, W, 3) uint8


def make_texture(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Procedural RGB texture: multi-scale colour noise, random shapes and text."""
    tex = np.zeros((height, width, 3), np.float32)
    for cell, weight in ((64, 0.45), (16, 0.3), (4, 0.25), (2, 0.15)):
        small = rng.uniform(0, 1, (max(height // cell, 2), max(width // cell, 2), 3)).astype(np.float32)
        tex += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) * weight
    tex = np.clip((tex - 0.1) * 255, 0, 255).astype(np.uint8)
    for _ in range(int(height * width / 800)):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(3, 18))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.circle(tex, (x, y), r, colour, -1 if rng.random() < 0.5 else 2, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(tex, (x, y), (x + r, y + int(rng.integers(3, 18))), colour, -1)
        else:
            text = "".join(chr(c) for c in rng.integers(65, 91, 3))
            cv2.putText(tex, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, r / 20, colour, 2, cv2.LINE_AA)
    return tex


def make_planes(rng: np.random.Generator, pixels_per_metre: float = 70.0, repeat: int = 1) -> list[Plane]:
    """A back wall, two side walls at an angle, a ground plane and three boxes' fronts;
    with `repeat` > 1 each texture is a tile repeated repeat x repeat times (like a facade's
    windows: many look-alike features, so more wrong nearest neighbours)."""

    def plane(origin, u, v, size):
        u, v = np.asarray(u, float), np.asarray(v, float)
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        h, w = int(size[1] * pixels_per_metre), int(size[0] * pixels_per_metre)
        tile = make_texture(-(-h // repeat), -(-w // repeat), rng)
        return Plane(np.asarray(origin, float), u, v, size, np.tile(tile, (repeat, repeat, 1))[:h, :w])

    return [
        plane([-8, -4, 12], [1, 0, 0], [0, 1, 0], (16, 7)),  # back wall, z = 12
        plane([-8, -4, 4], [0, 0, 1], [0, 1, 0], (8, 7)),  # left wall
        plane([8, -4, 12], [0, 0, -1], [0, 1, 0], (8, 7)),  # right wall
        plane([-8, 3, 3], [1, 0, 0], [0, 0, 1], (16, 9)),  # ground, y = 3 (y points down)
        plane([-3.5, -0.5, 7.5], [1, 0, 0.3], [0, 1, 0], (2.5, 3.5)),  # boxes in front
        plane([1.5, -1.5, 8.5], [1, 0, -0.4], [0, 1, 0], (2.5, 4.5)),
        plane([-0.8, 0.8, 5.5], [1, 0, 0], [0, 1, 0], (1.8, 2.2)),
    ]


def look_at(center: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at `center` looking at `target` (y down, no tilt)."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    roll = np.radians(roll_deg)
    Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    R = Rz @ R
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ center)


def render(planes: list[Plane], camera: pycolmap.Camera, pose: pycolmap.Rigid3d) -> np.ndarray:
    """Render the planes (far to near) into an RGB image; the background is grey."""
    K = camera.calibration_matrix()
    R, t = pose.rotation.matrix(), pose.translation
    w, h = camera.width, camera.height
    image = np.full((h, w, 3), 90, np.uint8)
    center = -R.T @ t
    order = sorted(planes, key=lambda p: -np.linalg.norm(p.origin + p.u * p.size[0] / 2 + p.v * p.size[1] / 2 - center))
    for p in order:
        th, tw = p.texture.shape[:2]
        # Texture pixel (a, b) -> world origin + a * su * u + b * sv * v -> image.
        su, sv = p.size[0] / tw, p.size[1] / th
        H = K @ np.stack([R @ p.u * su, R @ p.v * sv, R @ p.origin + t], 1)
        # COLMAP's K has its origin at the pixel corner; cv2 maps pixel centers.
        shift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]]) @ H @ np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        warped = cv2.warpPerspective(p.texture, shift, (w, h), flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full((th, tw), 255, np.uint8), shift, (w, h), flags=cv2.INTER_NEAREST) > 0
        # A plane reaching behind the camera: keep only the pixels whose ray meets it in front.
        normal = R @ np.cross(p.u, p.v)
        offset = normal @ (R @ p.origin + t)
        rays = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1) @ np.linalg.inv(K)[:2, :2].T
        rays = rays + np.linalg.inv(K)[:2, 2]
        along = rays @ normal[:2] + normal[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            mask &= offset / along > 0.1
        image[mask] = warped[mask]
    return image


def make_views(conf: dict) -> tuple[list[View], list[int], list[View]]:
    """Views along a path (database + day queries) and night views near the day queries."""
    rng = np.random.default_rng(conf["seed"])
    planes = make_planes(rng, repeat=conf.get("texture_repeat", 1))
    w, h, f = conf["width"], conf["height"], conf["focal"]
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
    n = conf["num_db"] + conf["num_queries"]
    xs = np.linspace(-3.0, 3.0, n)
    query_idx = sorted({int(round(i)) for i in np.linspace(1, n - 2, conf["num_queries"])})
    views, night_views = [], []
    for i, x in enumerate(xs):
        center = np.array([x, rng.uniform(-0.4, 0.2), rng.uniform(-0.5, 0.5)])
        target = np.array([0.3 * x + rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 10.0])
        pose = look_at(center, target, rng.uniform(-4, 4))
        views.append(View(f"{i:04d}.jpg", render(planes, camera, pose), camera, pose))
        if i in query_idx:  # a night photo from a nearby viewpoint
            center = center + rng.uniform(-1, 1, 3) * conf["night_offset"]
            pose = look_at(center, target + rng.uniform(-1, 1, 3), rng.uniform(-8, 8))
            image = night.render(render(planes, camera, pose), conf["night"], rng)
            night_views.append(View(f"{i:04d}_night.jpg", image, camera, pose))
    return views, query_idx, night_views


SCENE_RECORD = "demo_scene.json"  # in the scene's folder: the variant's conf it was made with


def variant_name(conf: dict) -> str:
    """The name of the variant in `confs` with this conf, or "a custom conf"."""
    return next((repr(name) for name, c in confs.items() if _as_json(c) == _as_json(conf)), "a custom conf")


def _as_json(value):
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def _made_with(output_dir: Path, conf: dict) -> dict | None:
    """The conf the complete scene in output_dir was made with: its record. Without one (an
    older version wrote it): `conf` where the scene's database images and camera are those of
    `conf` and of no other variant but "default" (the variant older versions made unless told
    otherwise: "easy" has its sizes too), else None (not known)."""
    record = output_dir / SCENE_RECORD
    if record.exists():
        return json.loads(record.read_text())["conf"]
    num_db = len(list((output_dir / "images_upright" / "db").glob("*.jpg")))
    intrinsics = (output_dir / "3D-models" / "database_intrinsics.txt").read_text().split()
    shown = (num_db, int(intrinsics[2]), int(intrinsics[3]), float(intrinsics[4]))
    fits = [c for c in confs.values() if (c["num_db"], c["width"], c["height"], c["focal"]) == shown]
    if conf not in fits or (len(fits) > 1 and _as_json(conf) != _as_json(confs["default"])):
        return None
    logger.info(
        "The demo scene in %s does not record its variant (an older version): taken as %s.",
        output_dir,
        variant_name(conf),
    )
    atomic_write_text(record, json.dumps({"conf": conf}, indent=1, sort_keys=True) + "\n")
    return conf


def main(output_dir: Path, conf: dict | str = "default") -> Path:
    """Write the demo scene in the Aachen layout into `output_dir`, with the variant `conf`
    (a name of `confs` or a conf), recorded in output_dir/demo_scene.json. A complete scene
    there is kept when made with that conf; another variant's is refused (an error naming the
    folder): what was computed from it in the export folder would not be of this scene."""
    output_dir = Path(output_dir)
    if isinstance(conf, str) and conf not in confs:
        raise ValueError(f"Unknown demo scene variant {conf!r}: choose from {', '.join(confs)}.")
    conf = confs[conf] if isinstance(conf, str) else conf
    if (output_dir / "ground_truth.txt").exists():
        made = _made_with(output_dir, conf)
        if made is None or _as_json(made) != _as_json(conf):
            held = (
                "a demo scene that does not record its variant"
                if made is None
                else f"the demo scene {variant_name(made)}"
            )
            raise ValueError(
                f"{output_dir} holds {held}, not {variant_name(conf)}: use another --export_dir, or delete "
                f"{output_dir} (and what was computed from it) to make this one."
            )
        logger.info("Demo scene %s already in %s.", variant_name(conf), output_dir)
        return output_dir
    views, query_idx, night_views = make_views(conf)
    write_layout(
        views,
        query_idx,
        output_dir,
        camera_name="demo",
        night_conf=conf["night"],
        night_views=night_views,
        seed=conf["seed"],
    )
    atomic_write_text(output_dir / SCENE_RECORD, json.dumps({"conf": conf}, indent=1, sort_keys=True) + "\n")
    return output_dir


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.demo", __doc__)
    parser.add_argument("--export_dir", type=Path, required=True, help="the dataset folder to write (Aachen layout)")
    parser.add_argument("--conf", default="default", choices=list(confs), help="demo scene variant")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.demo` with these arguments."""
    args = parser().parse_args(argv)
    main(args.export_dir, args.conf)


if __name__ == "__main__":
    sys.exit(cli())
