"""HLoc's own pipeline with "mgnet" as its matcher, on the tiny demo scene (pipelines.demo:
5 database images and 2 day queries of 320x240): HLoc's extract_features ("sift"),
pairs_from_exhaustive, match_features with {"output": "matches-mgnet", "model": {"name":
"mgnet"}}, triangulation from the known poses and localize_sfm. Needs the real HLoc (`pip
install --no-deps ../shared/hloc`, as .ci/run does); skipped where it is not installed.

The matches HLoc writes are those filter_matches keeps: the same features file, the mutual
nearest neighbours the default weights take, K guessed from image_size (HLoc's
match_features passes no intrinsics), the default weights and threshold.
"""

import numpy as np
import pytest

from mgnet_hloc import filter_matches
from mgnet_hloc.io import read_features
from mgnet_hloc.nearest_neighbor import match_nearest_neighbor
from pipelines import demo, models
from pipelines.evaluation import pose_errors
from pipelines.results import read_poses

hloc = pytest.importorskip("hloc", reason="the real HLoc is not installed (pip install --no-deps ../shared/hloc)")
from hloc import extract_features, localize_sfm, match_features, pairs_from_exhaustive, triangulation  # noqa: E402
from hloc.utils.io import get_matches  # noqa: E402
from hloc.utils.parsers import parse_retrieval  # noqa: E402

pytestmark = pytest.mark.slow  # the fixture: the demo scene and HLoc's five steps, ~8 s on 2 cores

CONF = {"output": "matches-mgnet", "model": {"name": "mgnet", "weights": "default"}}


@pytest.fixture(scope="module")
def hloc_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("real_hloc")
    dataset = demo.main(root / "dataset", "tiny")
    images, outputs = dataset / "images_upright", root / "outputs"
    reference = outputs / "reference"  # the NVM's known poses as a COLMAP model, for HLoc
    models.main(dataset / "3D-models/aachen_cvpr2018_db.nvm", reference, dataset / "3D-models/database_intrinsics.txt")
    db = [line.split()[0] for line in (dataset / "3D-models/database_intrinsics.txt").read_text().splitlines()]
    queries = dataset / "queries/day_time_queries_with_intrinsics.txt"
    query_names = [line.split()[0] for line in queries.read_text().splitlines()]

    features = extract_features.main(extract_features.confs["sift"], images, outputs, image_list=db + query_names)
    pairs_db, pairs_loc = outputs / "pairs-db.txt", outputs / "pairs-loc.txt"
    pairs_from_exhaustive.main(pairs_db, image_list=db)
    pairs_from_exhaustive.main(pairs_loc, image_list=query_names, ref_list=db)
    matches_db = match_features.main(CONF, pairs_db, features.stem, outputs)
    matches_loc = match_features.main(CONF, pairs_loc, features.stem, outputs)
    # estimate_two_view_geometries: HLoc's default verification (the known poses' epipolar
    # check) writes pycolmap.TwoViewGeometry(inlier_matches=...), whose configuration is
    # UNDEFINED; pycolmap 4.2.1's triangulation skips those ("two-view geometries with
    # UNDEFINED configuration (written by an outdated producer); they are skipped") and
    # triangulates 0 points, after which localize_sfm gives every query the pose of a database
    # image. HLoc's other path, pycolmap.verify_matches, writes configured geometries.
    reconstruction = triangulation.main(
        outputs / "sfm", reference, images, pairs_db, features, matches_db, estimate_two_view_geometries=True
    )
    results = outputs / "results.txt"
    localize_sfm.main(reconstruction, queries, pairs_loc, features, matches_loc, results)
    return {
        "dataset": dataset,
        "features": features,
        "pairs": {pairs_db: matches_db, pairs_loc: matches_loc},
        "reconstruction": reconstruction,
        "results": results,
        "db": db,
        "queries": query_names,
    }


def test_hloc_writes_the_matches_filter_matches_keeps(hloc_run):
    """On every pair HLoc matched (10 database pairs, 2 x 5 query pairs), its matches file
    holds exactly filter_matches' kept mutual nearest neighbours, with their scores as
    float16 (HLoc's storage)."""
    features, checked = hloc_run["features"], []
    for pairs, matches_file in hloc_run["pairs"].items():
        for name0, names1 in parse_retrieval(pairs).items():
            for name1 in names1:
                feats0, feats1 = read_features(features, name0), read_features(features, name1)
                matches = match_nearest_neighbor(feats0["descriptors"], feats1["descriptors"], mutual_check=True)
                keep, scores = filter_matches(feats0, feats1, matches, None, None)
                hloc_matches, hloc_scores = get_matches(matches_file, name0, name1)
                assert 0 < keep.sum() < len(matches), (name0, name1)
                np.testing.assert_array_equal(hloc_matches, matches[keep])
                np.testing.assert_array_equal(hloc_scores, scores[keep].astype(np.float16))
                checked.append((name0, name1))
    assert len(checked) == 10 + 2 * 5


def test_hloc_triangulates_and_localizes_with_the_mgnet_matches(hloc_run):
    """HLoc's triangulation keeps the 5 known poses and triangulates points seen in every
    database image; localize_sfm puts both day queries within 5 cm and 0.5 deg of their
    ground truth (the pose of a database image instead, HLoc's fallback, is over 1 m off)."""
    reconstruction = hloc_run["reconstruction"]
    assert sorted(image.name for image in reconstruction.images.values()) == hloc_run["db"]
    assert reconstruction.num_points3D() > 50
    assert all(image.num_points3D > 20 for image in reconstruction.images.values())
    gt = read_poses(hloc_run["dataset"] / "ground_truth.txt")
    results = read_poses(hloc_run["results"])
    assert sorted(results) == sorted(name.split("/")[-1] for name in hloc_run["queries"])
    errors = pose_errors(results, {name: gt[name] for name in results})
    assert all(position < 0.05 and rotation < 0.5 for position, rotation in errors.values()), errors
