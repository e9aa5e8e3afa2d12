"""AdaLAM (Cavalli et al., ECCV 2020) as a matcher with HLoc's interface: kornia's AdalamFilter.

The settings are those of HLoc's "adalam" matcher (hloc/matchers/adalam.py). AdaLAM matches
every keypoint of image 0 to its nearest neighbour in image 1 (squared L2 distances of the
descriptors) and keeps the matches that local affine RANSACs around confident, spread-out
seed matches accept; the local models read the keypoints' scales and orientations (SIFT's,
degrees, as HLoc's "dog" extractor and mgnet_hloc.extract_features store them in
features.h5). Only the change of orientation and of scale between the images is read, and
the image sizes only through their areas. Packed binary descriptors (uint8: ORB) are matched by
Hamming distance instead (mgnet_hloc.nearest_neighbor), their nearest neighbours filtered by
filter_nearest_neighbors, as MGNetMatcher and eval_homography run AdaLAM.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from . import validation
from .nearest_neighbor import is_binary, nearest_neighbors_with_side_information

FEATURE_KEYS = ("keypoints", "descriptors", "image_size", "scales", "oris")  # the features.h5 datasets it reads


def confidence_scores(inverse_confidence: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """AdaLAM's inverse confidences 1 / c of accepted matches -> 1 - min_confidence / c: 0 at
    the acceptance limit, towards 1 for confident ones."""
    return (1 - min_confidence * inverse_confidence).clamp(min=0)


def filter_nearest_neighbors(
    adalam, kpts0, kpts1, nn, ratio, mutual, scales0, scales1, oris0, oris1, size0, size1
) -> tuple[torch.Tensor, torch.Tensor]:
    """AdaLAM (kornia's AdalamFilter `adalam`) on the nearest-neighbour matches of every
    keypoint of image 0: pixels kpts0 (N0, 2), kpts1 (N1, 2), nn (N0,) the index in image 1,
    ratio (N0,) Lowe's ratio of the descriptor distances, mutual (N0,) bool, the keypoints'
    scales and oris (degrees), sizes (w, h) -> accepted (N0,) bool, whether AdaLAM keeps each
    keypoint's match, and its confidence score (N0,) (confidence_scores; 0 where rejected).
    The same as kornia's match_and_filter on the descriptors: it scores the matches by the
    ratio of the squared distances and seeds from the mutual ones. kpts1, scales1 and oris1
    may also be given per match ((N0, ...), nn = arange(N0)): AdaLAM reads them only there."""
    device = adalam.config["device"]
    n0 = len(nn)
    accepted = torch.zeros(n0, dtype=torch.bool, device=device)
    score = torch.zeros(n0, device=device)
    if n0 < 2 or len(kpts1) < 2:  # kornia's match_and_filter matches nothing there
        return accepted, score
    as_float = lambda x: torch.as_tensor(x, dtype=torch.float32, device=device).contiguous()  # noqa: E731
    idxs, inverse_confidence = adalam.filter_matches(
        as_float(kpts0),
        as_float(kpts1),
        torch.as_tensor(nn, device=device).long(),
        as_float(ratio) ** 2,
        torch.as_tensor(mutual, device=device).bool(),
        [float(v) for v in size0],
        [float(v) for v in size1],
        as_float(oris0).reshape(-1),
        as_float(oris1).reshape(-1),
        as_float(scales0).reshape(-1),
        as_float(scales1).reshape(-1),
        return_dist=True,
    )
    idxs = idxs.to(device)
    accepted[idxs[:, 0]] = True
    score[idxs[:, 0]] = confidence_scores(inverse_confidence[:, 0].to(score), adalam.config["min_confidence"])
    return accepted, score


@lru_cache(maxsize=None)
def hloc_filter(device: str = "cpu"):
    """kornia's AdalamFilter with HLoc's "adalam" settings on `device`, built once."""
    from kornia.feature.adalam import AdalamFilter  # here: importing kornia takes a second

    return AdalamFilter({**AdalamMatcher.default_conf, "device": torch.device(device)})


class AdalamMatcher(torch.nn.Module):
    """HLoc's "adalam" matcher (same options, same outputs): data with keypoints0/1
    (B, N, 2), descriptors0/1 (B, D, N), scales0/1 (B, N), oris0/1 (B, N) degrees and
    image_size0/1 (B, 2) -> matches0 (B, N0) long (index into image 1 or -1) and
    matching_scores0 (B, N0): 1 - min_confidence / c for the confidence c of the local
    RANSAC that accepted the match (0 at the acceptance limit, towards 1 for confident ones;
    0 for the ratio-test matches kornia returns when no seed survives and for rejected ones).
    """

    default_conf = {
        "area_ratio": 100,
        "search_expansion": 4,
        "ransac_iters": 128,
        "min_inliers": 6,
        "min_confidence": 200,
        "orientation_difference_threshold": 30,
        "scale_rate_threshold": 1.5,
        "detected_scale_rate_threshold": 5,
        "refit": True,
        "force_seed_mnn": True,
        "device": None,  # None: the device of the inputs
    }
    required_inputs = [f"{key}{i}" for key in FEATURE_KEYS for i in (0, 1)]
    feature_keys = FEATURE_KEYS

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = validation.with_defaults(conf, self.default_conf, "adalam")
        from kornia.feature.adalam import AdalamFilter  # here: importing kornia takes a second

        # kornia reads its whole config (it merges no defaults) and moves the inputs to its "device"
        self.adalam = AdalamFilter(dict(self.conf))

    @torch.no_grad()
    def forward(self, data: dict) -> dict[str, torch.Tensor]:
        missing = [k for k in self.required_inputs if k not in data]
        if missing:
            raise ValueError(f"AdaLAM needs the inputs {missing} (scales, oris: SIFT's datasets in features.h5).")
        kpts0 = data["keypoints0"]
        self.adalam.config["device"] = torch.device(self.conf["device"] or kpts0.device)
        n0 = kpts0.shape[1]
        matches0, scores0 = [], []
        for b in range(kpts0.shape[0]):
            if is_binary(data["descriptors0"]):
                m, s = self._binary(data, b)
                matches0.append(m)
                scores0.append(s)
                continue
            idxs, dists = self.adalam.match_and_filter(
                kpts0[b],
                data["keypoints1"][b],
                data["descriptors0"][b].T,
                data["descriptors1"][b].T,
                data["image_size0"][b].tolist(),
                data["image_size1"][b].tolist(),
                data["oris0"][b],
                data["oris1"][b],
                data["scales0"][b],
                data["scales1"][b],
                return_dist=True,
            )
            m = torch.full((n0,), -1, dtype=torch.long, device=kpts0.device)
            s = torch.zeros(n0, device=kpts0.device)
            idxs = idxs.to(kpts0.device)
            m[idxs[:, 0]] = idxs[:, 1]
            s[idxs[:, 0]] = confidence_scores(dists[:, 0].to(s), self.conf["min_confidence"])
            matches0.append(m)
            scores0.append(s)
        return {"matches0": torch.stack(matches0), "matching_scores0": torch.stack(scores0)}

    def _binary(self, data: dict, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """matches0 (N0,) and scores (N0,) of pair b of uint8 binary descriptors: AdaLAM on the
        Hamming nearest neighbours of every keypoint of image 0 (filter_nearest_neighbors)."""
        nn, ratio, mutual = nearest_neighbors_with_side_information(data["descriptors0"][b], data["descriptors1"][b])
        device = data["keypoints0"].device
        features = [data[f"{k}{i}"][b] for k in ("scales", "oris") for i in (0, 1)]
        sizes = (data["image_size0"][b].tolist(), data["image_size1"][b].tolist())
        accepted, score = filter_nearest_neighbors(
            self.adalam, data["keypoints0"][b], data["keypoints1"][b], nn, ratio, mutual, *features, *sizes
        )
        accepted, score = accepted.to(device), score.to(device)
        return torch.where(accepted, nn.to(device), -1), torch.where(accepted, score, 0.0)
