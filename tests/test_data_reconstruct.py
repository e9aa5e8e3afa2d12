"""Unposed photos -> pseudo ground truth: weak models are refused with the reason, and
data manifests resolve their sources."""

import json
from pathlib import Path

import pytest

from mgnet_hloc.training.data.build import read_manifest
from mgnet_hloc.training.data.reconstruct import WeakReconstructionError, check_model, confs


def test_weak_models_are_refused_with_every_reason(tmp_path):
    conf = confs["default"]
    good = {"images": 10, "registered": 9, "points": 5000, "mean_reprojection_error_px": 0.7}
    check_model(good, conf, tmp_path)
    with pytest.raises(WeakReconstructionError, match=r"5 of 10 images registered \(at least 6") as error:
        check_model({**good, "registered": 5, "points": 12, "mean_reprojection_error_px": 3.0}, conf, tmp_path)
    assert "12 points" in str(error.value) and "3.00 px" in str(error.value) and str(tmp_path) in str(error.value)
    with pytest.raises(WeakReconstructionError, match="reprojection"):
        check_model({**good, "mean_reprojection_error_px": float("nan")}, conf, tmp_path)


def test_manifest_paths_and_errors(tmp_path):
    manifest = tmp_path / "m.json"
    manifest.write_text(
        json.dumps(
            {
                "_comment": "x",
                "sources": [
                    {"kind": "strecha", "path": "strecha/entry-P10"},
                    {
                        "kind": "colmap",
                        "path": "fox/sparse",
                        "images": "fox/images",
                        "exclude": ["a.jpg"],
                        "_note": "y",
                    },
                    {"kind": "photos", "path": "photos"},
                ],
            }
        )
    )
    sources = read_manifest(manifest, tmp_path / "root")
    assert sources[0]["path"] == tmp_path / "root" / "strecha/entry-P10"
    assert sources[1] == {
        "kind": "colmap",
        "path": tmp_path / "root" / "fox/sparse",
        "images": tmp_path / "root" / "fox/images",
        "exclude": ["a.jpg"],
    }
    assert read_manifest(manifest)[2]["path"] == tmp_path / "photos"  # default root: the manifest's folder
    manifest.write_text(json.dumps([{"kind": "video", "path": "x"}]))
    with pytest.raises(ValueError, match="m.json: source 0"):
        read_manifest(manifest)


def test_project_manifests_keep_validation_fresh_and_held_out_scenes_out_of_training():
    configs = Path(__file__).parents[1] / "configs"

    def scene(source):  # the scene folder: SOURCES/strecha/fountain-P11, SOURCES/fox, ...
        path = source["path"]
        return path.parent if path.name in ("images", "sparse") else path

    val = read_manifest(configs / "data-val.json", Path("SOURCES"))
    fresh = read_manifest(configs / "data-fresh.json", Path("SOURCES"))
    manifests = ("data-train.json", "data-train-more.json")
    train = [s for m in manifests for s in read_manifest(configs / m, Path("SOURCES"))]
    assert {scene(s).name for s in val} == {"fountain-P11", "vggsfm_british_museum", "vggsfm_kitchen"}
    assert not {scene(s) for s in val} & {scene(s) for s in train}
    names = [s.get("name", s["path"].name) for s in train + val + fresh]
    assert not {scene(s) for s in fresh} & {scene(s) for s in train + val} and len(set(names)) == len(names)
    held_out = ("castle-P19", "castle-P30", "lund_door", "imb_reichstag")
    assert not [s for s in val + train + fresh if any(h in s["path"].as_posix() for h in held_out)]
    fox = [s for s in train if scene(s) == Path("SOURCES/fox")]
    assert len(fox) == 1 and "exclude" not in fox[0]  # fox trains in full, never split with validation
