"""MGNet: shapes, the properties of model.md, exact small cases, checkpoints."""

import itertools
import math

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from mgnet_hloc import MGNet, load_model, save_checkpoint
from mgnet_hloc import checkpoint as checkpoint_module
from mgnet_hloc.checkpoint import CheckpointError
from mgnet_hloc.geometry import essential_from_pose, symmetric_epipolar_distance
from mgnet_hloc.model import KEEP_SCORES, global_edges, global_edges_plain, keep_score, weighted_eight_point


def random_bn_statistics(model: MGNet, seed: int = 0) -> MGNet:
    """Non-trivial running statistics, so that eval-mode tests see real batch norms."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)
    return model


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return random_bn_statistics(MGNet()).eval()


def correspondences(b, n, seed=0):
    return torch.randn(b, n, 4, generator=torch.Generator().manual_seed(seed)) * 0.4


def test_parameter_count_is_the_papers_size():
    count = sum(p.numel() for p in MGNet().parameters())
    assert count == 1_286_397  # pinned: the README model card prints it
    assert 1.2e6 < count < 1.4e6  # the paper's 1.31 M


def test_default_configuration_is_the_papers():
    conf = MGNet().conf
    assert (conf["iterations"], conf["clusters"], conf["knn"], conf["channels"]) == (2, 100, 24, 128)
    assert conf["local_graphs"] == ("implicit", "explicit") and conf["global_graph"] == "gsda"


def test_output_shapes_and_ranges(model):
    with torch.no_grad():
        out = model(correspondences(2, 100))
    assert out["scores"].shape == (2, 100) and out["essential"].shape == (2, 3, 3)
    assert len(out["logits"]) == 4 and all(lg.shape == (2, 100) for lg in out["logits"])
    assert ((out["scores"] >= 0) & (out["scores"] <= 1)).all()
    assert torch.allclose(out["essential"].flatten(1).norm(dim=1), torch.ones(2))


@pytest.mark.parametrize("n", [0, 1, 2, 7, 8, 23, 24, 25])
def test_every_n(model, n):
    with torch.no_grad():
        out = model(correspondences(2, n))
    assert out["scores"].shape == (2, n)
    assert torch.isfinite(out["scores"]).all() and torch.isfinite(out["essential"]).all()
    for lg in out["logits"]:
        assert lg.shape == (2, n) and torch.isfinite(lg).all()
    if n < 8:  # E undetermined: zero, and scores are iteration 2's probabilities
        assert (out["essential"] == 0).all()
        assert torch.equal(out["scores"], out["probabilities"])


def test_permutation_equivariance(model):
    x = correspondences(1, 200, seed=1)
    perm = torch.randperm(200, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a, b = model(x), model(x[:, perm])
    torch.testing.assert_close(b["logits"][-1], a["logits"][-1][:, perm], atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(b["scores"], a["scores"][:, perm], atol=1e-2, rtol=1e-2)
    torch.testing.assert_close(b["essential"], a["essential"], atol=1e-4, rtol=1e-4)


def test_eval_is_deterministic(model):
    x = correspondences(1, 150)
    with torch.no_grad():
        a, b = model(x), model(x)
    assert torch.equal(a["scores"], b["scores"]) and torch.equal(a["essential"], b["essential"])


def test_batch_equals_single_pairs(model):
    x = correspondences(3, 120, seed=2)
    with torch.no_grad():
        batch = model(x)
        for i in range(3):
            single = model(x[i : i + 1])
            torch.testing.assert_close(single["logits"][-1], batch["logits"][-1][i : i + 1], atol=1e-3, rtol=1e-3)
            # the eight-point solve is fp64 (1e-2 with it in fp32, whose E rounding moved)
            torch.testing.assert_close(single["scores"], batch["scores"][i : i + 1], atol=1e-3, rtol=1e-3)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    model = MGNet().train()
    out = model(correspondences(2, 64))
    loss = sum(lg.square().mean() for lg in out["logits"]) + out["essential"].square().sum()
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


@pytest.mark.parametrize(
    "conf",
    [
        {"global_graph": "gcn"},
        {"global_graph": "gaa"},
        {"global_graph": "gaia"},
        {"global_graph": "gsda"},
        {"local_graphs": ["explicit", "implicit"]},
        {"local_graphs": ["implicit", "implicit"]},
        {"local_graphs": ["explicit", "explicit"]},
        {"local_graphs": ["implicit"]},
    ],
)
def test_ablation_variants_build_and_run(conf):
    model = MGNet(conf).eval()
    with torch.no_grad():
        out = model(correspondences(1, 50))
    assert out["scores"].shape == (1, 50) and torch.isfinite(out["scores"]).all()


def test_ablation_variants_differ_with_the_same_weights():
    """Each global graph computes something else from one set of weights (the shipped
    ones), and dropping the explicit local graph changes the output of the rest."""
    trained = load_model("default", "cpu")
    state, conf = trained.state_dict(), dict(trained.conf)
    side = torch.rand(2, 200, trained.input_channels - 4, generator=torch.Generator().manual_seed(4))
    x = torch.cat([correspondences(2, 200, seed=3), side], -1)  # side information, if the weights take it
    logits = {}
    for kind in ("gsda", "gcn", "gaa", "gaia"):
        variant = MGNet({**conf, "global_graph": kind}).eval()
        variant.load_state_dict(state)  # strict: the global graphs have no parameters of their own
        with torch.no_grad():
            logits[kind] = variant(x)["logits"][-1]
    for a, b in itertools.combinations(logits, 2):
        assert (logits[a] - logits[b]).abs().max() > 1e-2, (a, b)
    implicit_only = MGNet({**conf, "local_graphs": ["implicit"]}).eval()
    unexpected = implicit_only.load_state_dict(state, strict=False).unexpected_keys
    assert unexpected  # the explicit graph's parameters, left out
    with torch.no_grad():
        assert (implicit_only(x)["logits"][-1] - logits["gsda"]).abs().max() > 1e-2


@pytest.mark.parametrize("bad", [{"global_graph": "gat"}, {"local_graphs": ["knn"]}, {"implementation": "cuda"}])
def test_invalid_configuration_is_named(bad):
    with pytest.raises(ValueError, match=list(bad)[0]):
        MGNet(bad)


@pytest.mark.parametrize("global_graph", ["gsda", "gcn", "gaa", "gaia"])
def test_fast_implementation_equals_plain(global_graph):
    torch.manual_seed(0)
    fast = random_bn_statistics(MGNet({"global_graph": global_graph})).eval()
    plain = MGNet({"global_graph": global_graph, "implementation": "plain"}).eval()
    plain.load_state_dict(fast.state_dict())
    x = correspondences(2, 300, seed=5)
    with torch.no_grad():
        a, b = fast(x), plain(x)
    # iteration 1 agrees everywhere; in iteration 2, float-level differences of the prior
    # can swap near-tied kNN neighbours of a few nodes ("up to kNN ties")
    for la, lb in zip(a["logits"][:2], b["logits"][:2]):
        torch.testing.assert_close(la, lb, atol=2e-3, rtol=1e-3)
    assert ((a["logits"][-1] - b["logits"][-1]).abs() < 2e-3).float().mean() > 0.98
    # training mode (batch statistics) takes the same path for the edges
    fast.train()
    plain.train()
    torch.testing.assert_close(fast(x)["logits"][1], plain(x)["logits"][1], atol=2e-3, rtol=1e-3)


def test_global_edges_low_rank_equal_dense():
    g = torch.Generator().manual_seed(0)
    p = torch.relu(torch.tanh(torch.randn(2, 64, generator=g, dtype=torch.float64) * 2))
    v = torch.randn(2, 8, 64, generator=g, dtype=torch.float64)
    for kind in ("gsda", "gcn", "gaa", "gaia"):
        torch.testing.assert_close(global_edges(v, p, kind), global_edges_plain(v, p, kind), atol=1e-9, rtol=1e-9)


def test_gsda_degrees_differ_for_unequal_inputs():
    v = torch.ones(1, 1, 4)
    p = torch.tensor([[0.0, 0.3, 0.6, 0.9]])
    degrees = global_edges(v, p, "gsda")[0, 0]
    assert degrees.unique().numel() == 4
    assert (degrees.diff() > 0).all()  # more confident nodes get larger soft degrees
    # equal inputs: every column of A sums to 1 and the N x N matrix is constant, so D = 2 I
    same = global_edges(v, torch.full((1, 4), 0.5), "gsda")[0, 0]
    torch.testing.assert_close(same, torch.full((4,), 2.0))
    # a hand computation for two nodes, p = (0, 1): A = [[1/2, 1/(1+e)], [1/2, e/(1+e)]]
    d = global_edges(torch.ones(1, 1, 2), torch.tensor([[0.0, 1.0]]), "gsda")[0, 0]
    e = math.e
    torch.testing.assert_close(d, torch.tensor([1 + 0.5 + 1 / (1 + e), 1 + 0.5 + e / (1 + e)]))


def test_symmetric_epipolar_distance_by_hand():
    # R = I, t = (1, 0, 0): E = [[0, 0, 0], [0, 0, -1], [0, 1, 0]]
    E = torch.tensor(essential_from_pose(np.eye(3), np.array([1.0, 0, 0])))
    x0 = torch.tensor([[0.1, 0.2]], dtype=torch.float64)
    x1 = torch.tensor([[0.3, 0.5]], dtype=torch.float64)
    # x1^T E x0 = -0.5 + 0.2 = -0.3; |(E x0)_12|^2 = 1; |(E^T x1)_12|^2 = 1
    d = symmetric_epipolar_distance(x0, x1, E)
    torch.testing.assert_close(d, torch.tensor([0.09 * 2], dtype=torch.float64))


def test_weighted_eight_point_recovers_known_essential():
    g = np.random.default_rng(0)
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.5, 0.1, 0.2])
    X = np.c_[g.uniform(-1, 1, (50, 2)), g.uniform(3, 6, 50)]
    x0 = X[:, :2] / X[:, 2:]
    X1 = X @ R.T + t
    x1 = X1[:, :2] / X1[:, 2:]
    corr = torch.tensor(np.c_[x0, x1], dtype=torch.float64)[None]
    weights = torch.ones(1, 50, dtype=torch.float64)
    weights[0, :10] = 0  # zero weight: these may be arbitrary outliers
    corr[0, :10, 2:] = torch.tensor(g.uniform(-1, 1, (10, 2)))
    E_hat = weighted_eight_point(corr, weights)[0].numpy()
    E = essential_from_pose(R, t)
    E = E / np.linalg.norm(E)
    assert min(np.abs(E_hat - E).max(), np.abs(E_hat + E).max()) < 1e-6


def test_verification_score_is_half_at_the_threshold():
    # scores = exp(-ln 2 d / tau): 0.5 exactly where the paper's hard decision flips
    torch.manual_seed(0)
    model = MGNet().eval()
    with torch.no_grad():
        out = model(correspondences(1, 40))
    expected = torch.exp(-math.log(2) * out["epipolar_distance"] / model.conf["verification_threshold"])
    torch.testing.assert_close(out["scores"], expected)


def test_checkpoint_round_trip(tmp_path, model):
    path = save_checkpoint(tmp_path / "m.pt", model, metadata={"data": "synthetic", "steps": 3})
    loaded = load_model(path, device="cpu")
    assert not loaded.training
    x = correspondences(1, 60)
    with torch.no_grad():
        assert torch.equal(loaded(x)["scores"], model(x)["scores"])
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["metadata"] == {"data": "synthetic", "steps": 3}
    variant = save_checkpoint(tmp_path / "v.pt", MGNet({"global_graph": "gaa"}))
    assert load_model(variant).conf["global_graph"] == "gaa"


def test_random_initialisation_and_device():
    model = load_model(None, device="cpu")
    assert isinstance(model, MGNet) and not model.training
    assert next(model.parameters()).device.type == "cpu"


def test_missing_default_weights_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint_module, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    with pytest.raises(CheckpointError, match="default MGNet weights"):
        load_model("default")


class Evil:
    def __reduce__(self):
        return (print, ("executed",))


@pytest.mark.parametrize("kind", ["missing", "truncated", "text", "foreign", "pickled_code", "mismatch"])
def test_bad_checkpoints_name_the_file(tmp_path, model, kind):
    path = tmp_path / f"{kind}.pt"
    if kind == "truncated":
        save_checkpoint(path, model)
        path.write_bytes(path.read_bytes()[:5000])
    elif kind == "text":
        path.write_text("not a checkpoint")
    elif kind == "foreign":
        torch.save({"model": torch.zeros(3)}, path)
    elif kind == "pickled_code":
        torch.save({"format": checkpoint_module.FORMAT, "conf": {}, "state_dict": {}, "x": Evil()}, path)
    elif kind == "mismatch":
        save_checkpoint(path, model)
        ckpt = torch.load(path, weights_only=True)
        ckpt["conf"]["channels"] = 64
        torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match=str(path)):
        load_model(path, device="cpu")


@pytest.mark.slow
@pytest.mark.shared_data
def test_default_weights_are_shipped_and_trained():
    """The shipped weights are the trained ones, declare their input, and separate true
    from wrong matches on a real validation pair (fountain-P11, never trained on)."""
    from shared_data import strecha_scene

    from mgnet_hloc import extract_features
    from mgnet_hloc.checkpoint import DEFAULT_WEIGHTS, read_checkpoint
    from mgnet_hloc.evaluation.eval_pose import confs, evaluate_pair, pairs_from_strecha

    ckpt = read_checkpoint(DEFAULT_WEIGHTS)
    made_by = ckpt["metadata"]["made_by"]
    assert "training/consistency/config.json" in made_by and "training/negatives/config.json" in made_by
    cues = ["ratio", "log_scale_ratio", "orientation_difference", "neighbor_consistency"]
    assert ckpt["conf"]["side_information"] == cues and ckpt["conf"]["input_matches"] == "mutual"
    scene = strecha_scene("fountain-P11")
    pair = next(p for p in pairs_from_strecha(scene, 60.0) if (p.name0, p.name1) == ("0004.jpg", "0005.jpg"))
    feats = [
        extract_features.extract_sift(
            extract_features.read_image(scene / "images" / n), extract_features.confs["sift-4096"]
        )
        for n in (pair.name0, pair.name1)
    ]
    result = evaluate_pair(pair, *feats, ["MGNet+RANSAC"], load_model("default", device="cpu"), confs["default"])
    row = result["methods"]["MGNet+RANSAC"]
    # an untrained network keeps 7 % of the true matches here, at about the same precision
    assert row["correct"] / row["kept"] > 0.93 and row["correct"] / result["gt_inliers"] > 0.8
    assert max(row["errors"]) < 2.0  # degrees


def pad(pairs):
    """Pairs (N_i, 4) -> padded (B, N_max, 4) with random junk in the padding, mask (B, N_max)."""
    n = max(len(c) for c in pairs)
    x = torch.randn(len(pairs), n, 4, generator=torch.Generator().manual_seed(9)).to(pairs[0]) * 5
    mask = torch.zeros(len(pairs), n, dtype=torch.bool)
    for i, c in enumerate(pairs):
        x[i, : len(c)], mask[i, : len(c)] = c, True
    return x, mask


@pytest.mark.parametrize(
    "implementation, kind", [("fast", "verification"), ("plain", "verification"), ("fast", "adaptive")]
)
def test_padded_batch_equals_pairs_alone(implementation, kind):
    # float64: in fp32, rounding differences of iteration 1 are amplified by the context norm
    # of iteration 2's prior channel when a pair has a handful of nearly equal priors
    torch.manual_seed(0)
    model = random_bn_statistics(MGNet({"implementation": implementation, "keep_score": kind})).eval().double()
    # N < 8 (no E), N < k = 24 (all nodes neighbours), and larger pairs in one batch
    sizes = [5, 1, 17, 150, 300, 8]
    pairs = [correspondences(1, n, seed=n)[0].double() for n in sizes]
    x, mask = pad(pairs)
    with torch.no_grad():
        batch = model(x, mask)
        for i, (n, c) in enumerate(zip(sizes, pairs)):
            alone = model(c[None])
            for la, lb in zip(alone["logits"], batch["logits"]):
                torch.testing.assert_close(lb[i, :n], la[0], atol=1e-6, rtol=1e-6)
                assert (lb[i, n:] == 0).all()
            torch.testing.assert_close(batch["essential"][i], alone["essential"][0], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(alone["scores"], keep_score(kind, alone["verification"], alone["probabilities"]))
            torch.testing.assert_close(batch["scores"][i, :n], alone["scores"][0], atol=1e-3, rtol=1e-3)
            assert (batch["scores"][i, n:] == 0).all() and (batch["epipolar_distance"][i, n:] == float("inf")).all()


def test_mask_all_valid_is_no_mask_and_bad_masks_are_named(model):
    x = correspondences(2, 50)
    with torch.no_grad():
        assert torch.equal(model(x, torch.ones(2, 50, dtype=torch.bool))["scores"], model(x)["scores"])
        with pytest.raises(ValueError, match="at least one valid"):
            model(x, torch.tensor([[True] * 50, [False] * 50]))
        with pytest.raises(ValueError, match="mask must be bool"):
            model(x, torch.ones(2, 49, dtype=torch.bool))


def test_knn_chunks_equal_one_product(monkeypatch):
    from mgnet_hloc import knn

    x = torch.randn(2, 16, 1000, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(2, 1000, dtype=torch.bool)
    mask[1, 10:] = False  # 10 valid nodes, 24 neighbours: the nearest repeats
    whole = knn.knn_indices(x, 24, mask)
    monkeypatch.setattr(knn, "KNN_CHUNK_ENTRIES", 2 * 1000 * 7)  # chunks of 7 rows
    assert torch.equal(knn.knn_indices(x, 24, mask), whole)
    assert torch.equal(knn.knn_indices(x, 24), knn.knn_indices(x, 24, None))
    assert (whole[1, :10] < 10).all() and set(whole[1, 3].tolist()) == set(range(10))
    assert (whole[1, :10, 0] == torch.arange(10)).all()  # self is the nearest


def test_grouped_top_k_is_torch_topk():
    """The top k among the best groups of columns equals torch.topk: values, indices and their
    order, also with -inf columns of padding and with duplicate nodes (rows taken by topk)."""
    from mgnet_hloc.knn import TOPK_GROUP, grouped_top_k

    g = torch.Generator().manual_seed(0)
    sim = torch.randn(2, 30, 8 * TOPK_GROUP, generator=g)
    sim[:, :, 61:] = float("-inf")  # 61 real columns
    sim[1, 4, 3] = sim[1, 4, 7] = 10.0  # a tie among the top k + 1 of row 4
    values, indices = grouped_top_k(sim, 5, 61)
    expected = sim[..., :61].topk(5, dim=-1)
    assert torch.equal(values, expected.values) and torch.equal(indices, expected.indices)
    assert set(indices[1, 4, :2].tolist()) == {3, 7}
    # the groups are columns t + G j: the best of a row can sit in any group
    one = torch.zeros(1, 1, 8 * TOPK_GROUP)
    one[0, 0, torch.tensor([5, 13, 22, 47, 63])] = torch.tensor([5.0, 4.0, 3.0, 2.0, 1.0])
    assert grouped_top_k(one, 4, 64)[1].tolist() == [[[5, 13, 22, 47]]]


def test_knn_on_the_grouped_path_equals_torch_topk(monkeypatch):
    """fp32 similarities of 200-1535 columns go through grouped_top_k: the same neighbours as
    torch.topk, in the same order, duplicate nodes included."""
    from mgnet_hloc import knn

    x = torch.randn(1, 16, 600, generator=torch.Generator().manual_seed(1))
    x[..., 300:320] = x[..., 100:120]  # duplicate nodes: ties
    grouped = knn.knn_indices(x, 24)
    monkeypatch.setattr(knn, "TOPK_GROUP", 10**6)  # no grouped path
    assert torch.equal(grouped, knn.knn_indices(x, 24))


def test_folded_context_norm_is_the_three_steps():
    from mgnet_hloc.model import context_norm, context_norm_bn_relu

    g = torch.Generator().manual_seed(0)
    bn = torch.nn.BatchNorm1d(5).eval()
    bn.running_mean.copy_(torch.tensor([0.5, -1.0, 0.0, 2.0, 0.25]))
    bn.running_var.copy_(torch.tensor([1.0, 4.0, 0.25, 2.0, 1.0]))
    bn.weight.data.copy_(torch.tensor([1.0, 0.5, 2.0, -1.0, 1.5]))
    bn.bias.data.copy_(torch.tensor([0.0, 0.1, -0.2, 0.3, 1.0]))
    with torch.no_grad():
        for n in (1, 2, 7):
            x = torch.randn(2, 5, n, generator=g) * 3 + 1
            literal = torch.relu(bn(context_norm(x, 1e-3)))
            torch.testing.assert_close(context_norm_bn_relu(x, bn, 1e-3), literal, atol=1e-6, rtol=1e-6)
        # N = 1: the context norm is 0, so the result is relu(bn(0)) for every channel
        x = torch.randn(1, 5, 1, generator=g)
        expected = torch.relu(bn.bias - bn.weight * bn.running_mean / torch.sqrt(bn.running_var + bn.eps))
        torch.testing.assert_close(context_norm_bn_relu(x, bn, 1e-3)[0, :, 0], expected)
        mask = torch.tensor([[True] * 4 + [False] * 3])
        x = torch.randn(1, 5, 7, generator=g)
        torch.testing.assert_close(context_norm_bn_relu(x, bn, 1e-3, mask), torch.relu(bn(context_norm(x, 1e-3, mask))))


def test_chunks_are_cache_sized_on_the_cpu_only():
    from mgnet_hloc import knn

    assert knn.chunk_entries(torch.device("cpu"), 1234) == 1234
    assert knn.chunk_entries(torch.device("cuda"), 1234) == knn.ACCELERATOR_CHUNK_ENTRIES


def test_edge_chunks_equal_the_edges_with_batch_norms(monkeypatch, model):
    from mgnet_hloc import model as model_module

    graph = model.iterations[0].local_graphs[1]  # explicit graph, eval mode, non-trivial batch norms
    x = torch.randn(2, 128, 60, generator=torch.Generator().manual_seed(0))
    idx = model_module.knn_indices(x, 24)
    with torch.no_grad():
        literal = graph.edges_with_batch_norms(x, idx)
        whole = graph.edges_folded(x, idx)
        monkeypatch.setattr(model_module, "EDGE_CHUNK_ENTRIES", 7 * 24 * 128)  # 7 nodes: chunks span both pairs
        chunked = graph.edges_folded(x, idx)
    torch.testing.assert_close(whole, literal, atol=1e-5, rtol=1e-5)
    assert torch.equal(chunked, whole)


class _LargestTensor(TorchDispatchMode):
    """Records the largest storage (bytes) that any aten op returns while active."""

    def __init__(self):
        super().__init__()
        self.bytes = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor):
                self.bytes = max(self.bytes, t.untyped_storage().nbytes())
        return out


@pytest.mark.slow
def test_no_tensor_grows_faster_than_the_correspondences():
    """Memory linear in N: the kNN and the edges never hold an (N, N) or (N, k, C) tensor
    (an (N, N) fp32 matrix is 1.6 GB at N = 20,000). Pinned by the tensors the forward pass
    allocates, not by the process's peak, which counts torch's own footprint."""
    torch.manual_seed(0)
    model = MGNet().eval()
    largest = {}
    for n in (10_000, 20_000):
        with torch.no_grad(), _LargestTensor() as record:
            out = model(torch.randn(1, n, 4) * 0.5)
        assert out["scores"].shape == (1, n) and torch.isfinite(out["scores"]).all()
        largest[n] = record.bytes
        assert largest[n] <= 2048 * n  # at most 512 fp32 values per correspondence
    assert largest[20_000] <= 2.05 * largest[10_000]


def test_benchmark_speed_runs_the_default_weights(capsys):
    """The benchmark feeds the shipped weights the input they take (side information too)."""
    from mgnet_hloc.evaluation.benchmark import speed

    rows = speed(load_model("default", device="cpu"), torch.device("cpu"), [64], 1)
    printed = [line.split() for line in capsys.readouterr().out.splitlines() if line.strip().startswith("64 ")]
    # NN-mutual and filter_matches beside MGNet fp32, reduced precision, B = 8, B = 32
    assert [p[1:4] for p in printed] == [[r["matcher"], r["precision"], str(r["B"])] for r in rows]
    assert [(r["matcher"], r["B"]) for r in rows] == [
        ("NN-mutual", 1),
        ("filter_matches", 1),
        ("MGNet", 1),
        ("MGNet", 1),
        ("MGNet", 8),
        ("MGNet", 32),
    ]


@pytest.mark.slow
def test_compiled_benchmark_compares_with_fp32(capsys):
    """With the eager backend (tracing only, no code generation) the compiled network is
    the eager one: the same decisions."""
    from mgnet_hloc.evaluation.benchmark import compiled_speed

    rows = compiled_speed("cpu", [64, 100], 1, backend="eager")
    assert [r["N"] for r in rows] == [64, 100]
    assert all(r["same_compiled"] == r["same_eager"] and 0.9 <= r["same_eager"] <= 1 for r in rows)
    assert all(r["compiled_ms"] > 0 and r["first_call_s"] > 0 for r in rows)
    assert "torch.compile backend eager" in capsys.readouterr().out


def test_keep_scores_small_exact_cases():
    v = np.array([[1.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    p = np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(keep_score("verification", v, p), v)
    np.testing.assert_array_equal(keep_score("probability", v, p), p)
    np.testing.assert_array_equal(keep_score("combined", v, p), [[1, 0, 0, 0], [1, 1, 0, 0]])
    # trust = sum(p v) / sum(p): 1/2 in the first pair, 1 in the second (E verifies all of p)
    np.testing.assert_allclose(keep_score("adaptive", v, p), [[1, 0.5, 0.5, 0], [1, 1, 0, 0]])
    # E verifies none of the probable matches: the probability alone
    unverified = keep_score("adaptive", np.array([0.0, 0.0, 1.0]), np.array([0.9, 0.6, 0.0]))
    np.testing.assert_allclose(unverified, [0.9, 0.6, 0])
    for kind in KEEP_SCORES:  # torch as numpy; padding (zeros) changes nothing
        torch.testing.assert_close(
            keep_score(kind, torch.from_numpy(v), torch.from_numpy(p)), torch.from_numpy(keep_score(kind, v, p))
        )
        padded = keep_score(kind, np.pad(v, ((0, 0), (0, 3))), np.pad(p, ((0, 0), (0, 3))))
        np.testing.assert_allclose(padded[:, :4], keep_score(kind, v, p))
        np.testing.assert_array_equal(padded[:, 4:], 0)
    with pytest.raises(ValueError, match="keep_score must be one of"):
        keep_score("max", v, p)
