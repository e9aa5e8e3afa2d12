"""Stages keyed by content (issue 43 item 6): the key helper, the demo scene's variant, a folder
without a readable image."""

import json

import pytest

from mgnet_hloc import extract_features
from pipelines import aachen, demo


def test_image_key_names_sizes_and_times_and_skips_what_is_no_image(tmp_path, caplog):
    import cv2
    import numpy as np

    from pipelines import stage_keys

    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "sub" / "a.png"), np.zeros((4, 6), np.uint8))
    (tmp_path / "b.jpg").write_bytes(b"not a JPEG")
    with caplog.at_level("WARNING", logger="mgnet_hloc"):
        found = stage_keys.image_key(tmp_path)
    assert found.names == ["sub/a.png"] and found.skipped == ["b.jpg"]
    assert found.images["sub/a.png"] == stage_keys.file_key(tmp_path / "sub" / "a.png")
    assert caplog.messages == [f"Image folder {tmp_path}: 1 files skipped, not readable images: b.jpg."]
    with pytest.raises(ValueError, match="holds no readable image"):
        stage_keys.image_key(tmp_path, ["b.jpg", "missing.jpg"])


def test_stage_key_is_kept_redone_or_refused(tmp_path):
    from pipelines import stage_keys

    output = tmp_path / "out.txt"
    key = stage_keys.StageKey(output, {"images": {"a.jpg": [1, 2]}}, options={"mapper": "incremental"})
    assert key.reason(complete=False) == "missing"
    output.write_text("made")
    assert key.reason(complete=True) == "no record of its inputs (made by an older version)"
    key.done()
    assert key.reason(complete=True) is None
    more = stage_keys.StageKey(output, {"images": {"a.jpg": [1, 3], "b.jpg": [4, 5]}}, {"mapper": "incremental"})
    assert more.reason(True) == "1 image added (b.jpg); 1 image changed (a.jpg)" and more.digest != key.digest
    more.check_options()  # the same options
    other = stage_keys.StageKey(output, {"images": {"a.jpg": [1, 2]}}, options={"mapper": "global"})
    with pytest.raises(ValueError, match=r"out.txt was made with other options \(mapper: 'incremental', now 'gl"):
        other.check_options()
    assert json.loads(key.path.read_text())["digest"] == key.digest


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return demo.main(tmp_path_factory.mktemp("demo") / "dataset", "tiny")


def test_the_demo_scene_records_its_variant_and_refuses_another(tiny_scene, capsys):
    """`--demo_conf easy` into a folder holding another variant's scene: one error line naming it."""
    assert demo.main(tiny_scene, "tiny") == tiny_scene  # the same variant: kept
    with pytest.raises(ValueError, match=f"{tiny_scene} holds the demo scene 'tiny', not 'easy'"):
        demo.main(tiny_scene, "easy")
    export_dir = tiny_scene.parent
    assert aachen.cli(["--demo_conf", "easy", "--export_dir", str(export_dir), "--matchers", "NN-ratio"]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]  # after the log
    assert line.startswith(f"error: {tiny_scene} holds the demo scene 'tiny', not 'easy': use another --export_dir")
    recorded = json.loads((tiny_scene / demo.SCENE_RECORD).read_text())["conf"]
    assert recorded == json.loads(json.dumps(demo.confs["tiny"]))


def test_a_demo_scene_of_an_older_version_is_taken_by_its_size_only_where_that_tells(tiny_scene, tmp_path):
    old = tmp_path / "dataset"
    old.mkdir()
    for path in tiny_scene.rglob("*"):
        if path.is_file() and path.name != demo.SCENE_RECORD:
            (old / path.relative_to(tiny_scene)).parent.mkdir(parents=True, exist_ok=True)
            (old / path.relative_to(tiny_scene)).write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match="holds a demo scene that does not record its variant, not 'easy'"):
        demo.main(old, "easy")
    assert demo.main(old, "tiny") == old  # its size is tiny's only: taken as tiny, recorded
    assert (old / demo.SCENE_RECORD).exists()


def test_extraction_of_a_folder_without_readable_image_is_an_error(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    (images / "broken.jpg").write_bytes(b"not a JPEG")
    args = ["--image_dir", str(images), "--export_dir", str(tmp_path / "out"), "--conf", "sift"]
    assert extract_features.cli(args) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]  # after the log
    assert line == f"error: Image folder {images} holds no readable image: all 1 failed."


def test_aachen_features_are_extended_with_new_images_and_refuse_changed_ones(tiny_scene, tmp_path, caplog):
    """HLoc's skip-existing, keyed by content: new images extracted, old ones kept; an image
    rewritten since is refused (its old features made the kept matches)."""
    from mgnet_hloc.io import list_h5_names

    images = tmp_path / "images"
    names = sorted(p.relative_to(tiny_scene / "images_upright").as_posix() for p in tiny_scene.rglob("db/*.jpg"))
    for name in names:
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        (images / name).write_bytes((tiny_scene / "images_upright" / name).read_bytes())
    conf = {**extract_features.confs["sift-4096"], "output": "feats-test"}
    conf["model"] = {**conf["model"], "max_keypoints": 128}
    path = aachen.extract(conf, images, names[:3], tmp_path / "out")
    before = path.stat().st_mtime_ns
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert aachen.extract(conf, images, names, tmp_path / "out") == path
    assert sorted(list_h5_names(path)) == names
    added = ", ".join(names[3:])
    assert f"Features in {path}: {len(names) - 3} images added ({added}); extended." in caplog.messages
    assert path.stat().st_mtime_ns != before
    (images / names[0]).write_bytes((images / names[0]).read_bytes() + b"\0")
    with pytest.raises(ValueError, match=f"{path} holds features of 1 images changed since \\({names[0]}\\)"):
        aachen.extract(conf, images, names, tmp_path / "out")
