"""Tests for vln_policy.model (instruction / panorama / cross-modal graph encoders, scores)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from hnr_taichi import save_checkpoint
from vln_policy.graph import NodeKind, TopologicalMap
from vln_policy.model import (
    GASA,
    GraphSample,
    PolicyConfig,
    PolicyModel,
    collate_graphs,
    graph_sample_from_map,
    instruction_chunks,
    load_policy,
    path_branch_scores,
    relative_position_features,
    save_policy,
    view_chunk_similarities,
)
from vln_policy.teacher import (
    hard_target_loss,
    nearest_candidate_target,
    nearest_unvisited_target,
    soft_target_loss,
)


@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: with more threads, synchronisation costs more than the work."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


V, C, L = int(NodeKind.VISITED), int(NodeKind.CANDIDATE), int(NodeKind.LOOKAHEAD)
CFG = PolicyConfig(
    hidden_size=32,
    n_layers=2,
    n_heads=4,
    ffn_size=64,
    dropout=0.0,
    text_dim=16,
    view_dim=24,
    max_instruction_tokens=20,
    instruction_layers=1,
    panorama_layers=1,
)


def _model(seed: int = 0, cfg: PolicyConfig = CFG) -> PolicyModel:
    torch.manual_seed(seed)
    return PolicyModel(cfg).eval()


def _sample(kinds: list[int], parent: list[int], seed: int, hidden: int = 32) -> GraphSample:
    g = torch.Generator().manual_seed(seed)
    n = len(kinds)
    pos = torch.randn(n, 3, generator=g) * 2
    pos[:, 2] = 0
    d = torch.cdist(pos, pos)
    return GraphSample(
        features=torch.randn(n, hidden, generator=g),
        kinds=torch.tensor(kinds),
        rel_pos=relative_position_features(pos, pos[0], 0.3),
        distances=d,
        parent=torch.tensor(parent),
    )


def _words(model: PolicyModel, batch: int, lengths: list[int], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = max(lengths)
    feats = torch.randn(batch, n, CFG.text_dim, generator=g)
    mask = torch.arange(n)[None] < torch.tensor(lengths)[:, None]
    return model.encode_instruction(feats, mask), mask


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="n_heads"):
        PolicyConfig(hidden_size=30, n_heads=4)
    with pytest.raises(ValueError, match="dropout"):
        PolicyConfig(dropout=1.0)
    with pytest.raises(ValueError, match="n_layers"):
        PolicyConfig(n_layers=0)
    with pytest.raises(ValueError, match="distance_scale"):
        PolicyConfig(distance_scale=math.inf)
    with pytest.raises(TypeError, match="config"):
        PolicyModel({"hidden_size": 32})  # type: ignore[arg-type]
    assert PolicyConfig().n_layers == 4


def test_relative_position_features_convention():
    pos = torch.tensor([[0.0, 2.0, 0.0], [-1.0, 0.0, 5.0], [1.0, 1.0, 0.0]])
    agent = torch.tensor([1.0, 0.0, 0.0])
    rel = relative_position_features(pos, agent, 0.0)
    torch.testing.assert_close(rel[0, 0], torch.tensor(math.sqrt(5.0)))
    torch.testing.assert_close(rel[1], torch.tensor([2.0, 0.0, -1.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(rel[2], torch.tensor([1.0, 1.0, 0.0]), atol=1e-6, rtol=0)  # left
    # heading counter-clockwise by 90 deg: the node on the left is now straight ahead
    rel90 = relative_position_features(pos, agent, math.pi / 2)
    torch.testing.assert_close(rel90[2], torch.tensor([1.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    same = relative_position_features(agent[None], agent, 1.0)
    torch.testing.assert_close(same[0], torch.tensor([0.0, 0.0, 1.0]))


def test_forward_shapes_masks_and_padding_invariance():
    model = _model()
    a = _sample([V, V, C, C, L, L, C], [-1, -1, -1, -1, 2, 3, -1], seed=1)
    b = _sample([V, C, L], [-1, -1, 1], seed=2)
    batch = collate_graphs([a, b])
    assert batch.features.shape == (2, 7, 32) and batch.mask.sum().item() == 10
    words, wmask = _words(model, 2, [9, 5])
    out = model(words, wmask, batch)
    assert out.logits.shape == (2, 8) and out.branch_logits.shape == (2, 8)
    assert out.states.shape == (2, 8, 32)
    # STOP finite; visited and padding -inf; candidates and lookahead finite
    assert torch.isfinite(out.logits[:, 0]).all()
    assert out.logits[0, 1:3].eq(-math.inf).all() and torch.isfinite(out.logits[0, 3:]).all()
    assert out.logits[1, 1] == -math.inf and torch.isfinite(out.logits[1, 2:4]).all()
    assert out.logits[1, 4:].eq(-math.inf).all()
    # branch scores only at candidates (and STOP)
    assert torch.isfinite(out.branch_logits[0, [0, 3, 4, 7]]).all()
    assert out.branch_logits[0, [1, 2, 5, 6]].eq(-math.inf).all()
    # episode b alone gives the same scores as padded in the batch
    alone = model(words[1:, :5], wmask[1:, :5], collate_graphs([b]))
    torch.testing.assert_close(alone.logits[0], out.logits[1, :4], atol=1e-5, rtol=1e-5)


def test_scores_depend_on_instruction_and_node_features():
    model = _model()
    batch = collate_graphs([_sample([V, C, C, L], [-1, -1, -1, 1], seed=3)])
    w1, m1 = _words(model, 1, [6], seed=1)
    w2, m2 = _words(model, 1, [6], seed=2)
    o1, o2 = model(w1, m1, batch), model(w2, m2, batch)
    assert not torch.allclose(o1.logits[:, 2:], o2.logits[:, 2:])
    moved = batch._replace(features=batch.features + torch.randn_like(batch.features))
    assert not torch.allclose(model(w1, m1, moved).logits[:, 2:], o1.logits[:, 2:])


def test_gasa_matches_the_formula_and_masks_unreachable_nodes():
    torch.manual_seed(0)
    gasa = GASA(hidden=8, heads=1, dropout=0.0, distance_scale=2.0)
    x = torch.randn(1, 4, 8)
    dist = torch.tensor(
        [
            [0.0, 1.0, math.inf, 2.0],
            [1.0, 0.0, math.inf, 1.0],
            [math.inf] * 2 + [0.0, math.inf],
            [2.0, 1.0, math.inf, 0.0],
        ]
    )[None]
    mask = torch.tensor([[True, True, True, True]])
    out = gasa(x, dist, mask)
    # the formula by hand: Softmax(V Wq (V Wk)^T / sqrt(d) + E We) V Wv, then the output map
    q, k, v = gasa.qkv(x[0]).split(8, dim=-1)
    w, b = gasa.distance_bias.weight[0, 0], gasa.distance_bias.bias[0]
    e = torch.where(torch.isfinite(dist[0]), dist[0] / 2.0 * w + b, -math.inf)
    ref = gasa.out(torch.softmax(q @ k.T / math.sqrt(8) + e, dim=-1) @ v)
    torch.testing.assert_close(out[0], ref, atol=1e-5, rtol=1e-5)
    # node 2 is unreachable: changing it leaves the others alone, and it only sees itself
    x2 = x.clone()
    x2[0, 2] += 5.0
    out2 = gasa(x2, dist, mask)
    torch.testing.assert_close(out2[0, [0, 1, 3]], out[0, [0, 1, 3]])
    torch.testing.assert_close(out[0, 2], gasa.out(v[2]), atol=1e-5, rtol=1e-5)
    # a padding key is ignored too
    out3 = gasa(x2, dist.nan_to_num(posinf=1.0), torch.tensor([[True, True, False, True]]))
    torch.testing.assert_close(out3[0, [0, 1, 3]], out[0, [0, 1, 3]])


def test_path_branch_scores_hand_built():
    kinds = torch.tensor([[V, C, C, L, L, L, C, L]])
    parent = torch.tensor([[-1, -1, -1, 1, 1, 2, -1, 0]])  # node 7's parent is visited: ignored
    logits = torch.tensor([[9.0, 0.5, 2.0, 1.5, 0.2, 1.0, -1.0, 8.0]], requires_grad=True)
    mask = torch.ones(1, 8, dtype=torch.bool)
    s = path_branch_scores(logits, kinds, parent, mask)
    inf = -math.inf
    assert s[0].tolist() == [inf, 1.5, 2.0, inf, inf, inf, -1.0, inf]
    s[0, 1].backward()  # the gradient goes to the best node of branch 1: lookahead node 3
    assert logits.grad[0].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
    # masked lookahead nodes do not count
    mask[0, 3] = False
    assert path_branch_scores(logits, kinds, parent, mask)[0, 1].item() == 0.5


def test_targets_and_losses():
    kinds = torch.tensor([[V, C, C, L], [V, V, L, C]])
    mask = torch.tensor([[True, True, True, True], [True, True, True, False]])
    goal = torch.tensor([[0.5, 3.0, 2.0, 1.0], [5.0, 4.0, 1.0, 0.0]])
    soft = nearest_candidate_target(goal, kinds, mask)
    assert soft.tolist() == [[0, 0, 0, 1, 0], [1, 0, 0, 0, 0]]  # row 2: no real candidate
    soft_t = nearest_candidate_target(goal, kinds, mask, temperature=1.0)
    torch.testing.assert_close(soft_t[0, 2:4], torch.softmax(torch.tensor([-3.0, -2.0]), 0))
    stop = nearest_candidate_target(goal, kinds, mask, stop=torch.tensor([True, False]))
    assert stop[0].tolist() == [1, 0, 0, 0, 0]
    hard = nearest_unvisited_target(goal, kinds, mask)
    assert hard.tolist() == [4, 3]  # lookahead node 3 (1.0 m) beats candidates; row 2 node 2
    assert nearest_unvisited_target(
        goal, kinds, mask, stop=torch.tensor([False, True])
    ).tolist() == [4, 0]

    logits = torch.tensor([[0.1, -math.inf, 0.3, 1.2, 0.0]], requires_grad=True)
    target = torch.tensor([[0.0, 0.0, 0.25, 0.75, 0.0]])
    loss = soft_target_loss(logits, target)
    ref = -(0.25 * torch.log_softmax(logits, 1)[0, 2] + 0.75 * torch.log_softmax(logits, 1)[0, 3])
    torch.testing.assert_close(loss, ref)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    h = hard_target_loss(logits, torch.tensor([3]))
    torch.testing.assert_close(h, -torch.log_softmax(logits, 1)[0, 3])
    with pytest.raises(ValueError, match="target"):
        soft_target_loss(logits, target[:, :3])


def _one_map(feats, kinds, pos, parent):
    """The batch of one map: its nodes' view features, kinds, positions and parents, the
    agent at node 0."""
    sample = GraphSample(
        feats, kinds, relative_position_features(pos, pos[0], 0.0), torch.cdist(pos, pos), parent
    )
    return collate_graphs([sample])


def test_training_steps_reduce_the_loss_and_reach_every_module():
    torch.manual_seed(0)
    model = PolicyModel(CFG)
    g = torch.Generator().manual_seed(4)
    views = torch.randn(7, 12, CFG.view_dim, generator=g)
    view_mask = torch.ones(7, 12, dtype=torch.bool)
    view_mask[4:, 1:] = False  # single-view nodes
    angles = torch.arange(12.0)[None].expand(7, 12) * math.radians(30)
    kinds = torch.tensor([V, C, C, C, L, L, L])
    parent = torch.tensor([-1, -1, -1, -1, 1, 2, 3])
    pos = torch.randn(7, 3, generator=g)
    text = torch.randn(1, 8, CFG.text_dim, generator=g)
    tmask = torch.ones(1, 8, dtype=torch.bool)
    goal = torch.tensor([[4.0, 3.0, 2.5, 1.0, 3.0, 2.0, 0.5]])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        batch = _one_map(model.encode_views(views, view_mask, angles), kinds, pos, parent)
        out = model(model.encode_instruction(text, tmask), tmask, batch)
        target = nearest_candidate_target(goal, batch.kinds, batch.mask)
        loss = soft_target_loss(out.branch_logits, target) + hard_target_loss(
            out.logits, nearest_unvisited_target(goal, batch.kinds, batch.mask)
        )
        opt.zero_grad()
        loss.backward()
        if not losses:
            for name in ("instruction_encoder", "panorama_encoder", "graph_encoder", "score_head"):
                grads = [p.grad for n, p in model.named_parameters() if n.startswith(name)]
                assert any(gr is not None and gr.abs().sum() > 0 for gr in grads), name
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 3
    assert int(out.branch_logits.argmax()) == 4  # candidate 3 (nearest the goal)


def test_hard_target_is_the_soft_target_without_lookahead_nodes():
    """Without lookahead nodes (single-view) the unvisited nodes are the candidates and a
    branch's score is its candidate's, so both targets give the same loss (the
    hard-target ablation only exists for the lookahead variants); with a lookahead node
    nearest the goal they differ."""
    model = PolicyModel(CFG)
    g = torch.Generator().manual_seed(5)
    text = torch.randn(1, 8, CFG.text_dim, generator=g)
    tmask = torch.ones(1, 8, dtype=torch.bool)
    instruction = model.encode_instruction(text, tmask)

    def losses(kinds, parent, goal):
        n = len(kinds)
        views = torch.randn(n, 12, CFG.view_dim, generator=g)
        angles = torch.arange(12.0)[None].expand(n, 12) * math.radians(30)
        feats = model.encode_views(views, torch.ones(n, 12, dtype=torch.bool), angles)
        batch = _one_map(feats, kinds, torch.randn(n, 3, generator=g), parent)
        out = model(instruction, tmask, batch)
        soft = soft_target_loss(
            out.branch_logits, nearest_candidate_target(goal, batch.kinds, batch.mask)
        )
        hard = hard_target_loss(out.logits, nearest_unvisited_target(goal, batch.kinds, batch.mask))
        return soft, hard

    for _ in range(5):  # maps of visited nodes and candidates, the frontier of earlier steps too
        kinds = torch.tensor([V, V, C, C, C, C])
        goal = torch.rand(1, 6, generator=g) * 8.0
        soft, hard = losses(kinds, torch.full((6,), -1), goal)
        torch.testing.assert_close(soft, hard)
    kinds = torch.tensor([V, C, C, L])
    soft, hard = losses(kinds, torch.tensor([-1, -1, -1, 1]), torch.tensor([[3.0, 2.0, 2.5, 0.5]]))
    assert not torch.isclose(soft, hard)


def test_instruction_and_panorama_encoders_validate():
    model = _model()
    with pytest.raises(ValueError, match="max_instruction_tokens"):
        model.encode_instruction(torch.zeros(1, 21, 16), torch.ones(1, 21, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"text_mask: expected >= 1 real token.*\[1\]"):
        model.encode_instruction(torch.zeros(2, 3, 16), torch.tensor([[1, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="text_features"):
        model.encode_instruction(torch.zeros(1, 3, 8), torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="view_mask"):
        model.encode_views(
            torch.zeros(2, 12, 24), torch.zeros(2, 12, dtype=torch.bool), torch.zeros(2, 12)
        )
    assert model.encode_views(
        torch.zeros(0, 12, 24), torch.zeros(0, 12, dtype=torch.bool), torch.zeros(0, 12)
    ).shape == (0, 32)
    # masked views do not matter
    views = torch.randn(1, 12, 24)
    m = torch.zeros(1, 12, dtype=torch.bool)
    m[0, :3] = True
    ang = torch.zeros(1, 12)
    other = views.clone()
    other[0, 5:] = 100.0
    torch.testing.assert_close(model.encode_views(views, m, ang), model.encode_views(other, m, ang))
    with pytest.raises(ValueError, match=r"samples\[1\].distances"):
        a = _sample([V, C], [-1, -1], seed=0)
        b = _sample([V, C], [-1, -1], seed=1)
        collate_graphs([a, b._replace(distances=torch.zeros(3, 3))])


def test_with_random_clip_text_features_and_a_topological_map():
    from hnr_taichi.clip import ClipEncoder, random_clip

    enc = ClipEncoder(random_clip(seed=0))
    tokens = enc.text_token_features(["go past the red sofa and stop at the door", "turn left"])
    cfg = PolicyConfig(
        hidden_size=32,
        n_heads=4,
        ffn_size=64,
        n_layers=1,
        dropout=0.0,
        text_dim=enc.text_width,
        view_dim=enc.embed_dim,
    )
    model = _model(cfg=cfg)
    words = model.encode_instruction(tokens.features, tokens.mask)
    tmap = TopologicalMap()
    a = tmap.arrive([0.0, 0.0, 0.0])
    c1, c2 = tmap.add_candidates([[2.0, 0.0, 0.0], [0.0, -2.0, 0.0]])
    (la,) = tmap.add_lookahead(c1, [[4.0, 0.0, 0.0]])
    n = tmap.n_nodes
    feats = model.encode_views(
        torch.randn(n, 12, enc.embed_dim), torch.ones(n, 12, dtype=torch.bool), torch.zeros(n, 12)
    )
    parent = torch.full((n,), -1)
    parent[la] = c1
    sample = GraphSample(
        feats,
        torch.from_numpy(tmap.kinds),
        relative_position_features(torch.from_numpy(tmap.positions).float(), torch.zeros(3), 0.0),
        torch.from_numpy(tmap.distance_matrix()).float(),
        parent,
    )
    from_map = graph_sample_from_map(tmap, [0.0, 0.0, 0.0], 0.0, feats)
    for got, want in zip(from_map, sample, strict=True):
        torch.testing.assert_close(got, want.to(got.dtype))
    batch = collate_graphs([sample, sample])
    out = model(words, tokens.mask, batch)
    assert out.logits.shape == (2, 1 + n)
    assert out.logits[0, 1 + a] == -math.inf
    expected = torch.maximum(out.logits[:, 1 + c1], out.logits[:, 1 + la])
    torch.testing.assert_close(out.branch_logits[:, 1 + c1], expected)
    torch.testing.assert_close(out.branch_logits[:, 1 + c2], out.logits[:, 1 + c2])


def test_checkpoint_round_trip(tmp_path):
    model = _model(3)
    path = save_policy(tmp_path / "policy.pt", model, extra_state={"step": 11})
    loaded = load_policy(path)
    assert loaded.config == CFG and not loaded.training
    batch = collate_graphs([_sample([V, C, L], [-1, -1, 1], seed=5)])
    words, wmask = _words(model, 1, [4])
    torch.testing.assert_close(
        loaded(words, wmask, batch).logits, model(words, wmask, batch).logits, atol=0, rtol=0
    )
    save_checkpoint(tmp_path / "wp.pt", "waypoint_predictor", {"x": 1}, {"model": {}})
    with pytest.raises(ValueError, match="vln_policy"):
        load_policy(tmp_path / "wp.pt")


def test_graph_sample_from_map_uses_stored_features_and_keeps_autograd():
    tmap = TopologicalMap()
    leaf = torch.randn(4, requires_grad=True)
    tmap.arrive([0.0, 0.0, 0.0], feature=leaf * 2)
    (c,) = tmap.add_candidates([[0.0, 2.0, 0.0]], features=[torch.ones(4)])
    tmap.add_lookahead(c, [[0.0, 4.0, 0.0]])  # no feature: zeros
    sample = graph_sample_from_map(tmap, [0.0, 0.0, 0.0], math.pi / 2)
    assert sample.kinds.tolist() == [V, C, L] and sample.parent.tolist() == [-1, -1, c]
    torch.testing.assert_close(sample.features[2], torch.zeros(4))
    torch.testing.assert_close(sample.rel_pos[1], torch.tensor([2.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    assert sample.distances[0, 2] == pytest.approx(4.0)
    sample.features.sum().backward()
    torch.testing.assert_close(leaf.grad, torch.full((4,), 2.0))
    with pytest.raises(ValueError, match="features"):
        graph_sample_from_map(tmap, [0.0, 0.0, 0.0], 0.0, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="features"):
        graph_sample_from_map(TopologicalMap(), [0.0, 0.0, 0.0], 0.0)


# ----------------------------------------------------------------------------- text similarity

SIM_CFG = dataclasses.replace(CFG, text_similarity=True, max_chunks=3)


def test_instruction_chunks_cut_at_punctuation_and_connectives():
    text = "Exit the office. Turn left at the red sofa, and then stop by the lamp."
    assert instruction_chunks(text, 8) == [
        "Exit the office",
        "Turn left at the red sofa",
        "stop by the lamp",
    ]
    after = "Walk ahead after that go right into the bedroom next wait by the bed"
    assert instruction_chunks(after, 8) == [
        "Walk ahead",
        "go right into the bedroom",
        "wait by the bed",
    ]
    # beyond max_chunks the rest joins the last chunk; "sandy" is not cut at its "and"
    assert instruction_chunks("a. b. c. d, sandy e", 2) == ["a", "b c d sandy e"]
    assert instruction_chunks("go", 3) == ["go"]
    assert instruction_chunks("...", 3) == ["..."]
    with pytest.raises(ValueError, match="text"):
        instruction_chunks("  ", 3)
    with pytest.raises(ValueError, match="max_chunks"):
        instruction_chunks("go", 0)


def _unit(*shape: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)


def test_view_chunk_similarities_match_a_loop_over_views_and_chunks():
    g = torch.Generator().manual_seed(5)
    views = torch.randn(3, 4, 24, generator=g) * 3
    vmask = torch.tensor([[1, 1, 1, 1], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    chunks = _unit(2, 3, 24, seed=6) * 2  # normalised inside
    cmask = torch.tensor([[True, True, False], [True, False, False]])
    got = view_chunk_similarities(views, vmask, chunks, cmask)
    assert got.shape == (3, 2, 3)
    for n in range(3):
        for i in range(2):
            for j in range(3):
                want = 0.0
                if cmask[i, j] and vmask[n].any():
                    want = max(
                        float(torch.dot(views[n, v] / views[n, v].norm(), chunks[i, j] / 2))
                        for v in range(4)
                        if vmask[n, v]
                    )
                assert got[n, i, j].item() == pytest.approx(want, abs=1e-5)
    with pytest.raises(ValueError, match="chunks"):
        view_chunk_similarities(views, vmask, chunks[..., :5], cmask)


def _sim_batch(model: PolicyModel, n_instructions: int, seed: int):
    """A 4-node map whose features were encoded with ``n_instructions`` random chunk sets."""
    g = torch.Generator().manual_seed(seed)
    chunks = _unit(n_instructions, 3, 24, seed=seed + 1)
    cmask = torch.ones(n_instructions, 3, dtype=torch.bool)
    views = torch.randn(4, 5, 24, generator=g)
    feats = model.encode_views(
        views, torch.ones(4, 5, dtype=torch.bool), torch.zeros(4, 5), chunks, cmask
    )
    s = _sample([V, C, C, L], [-1, -1, -1, 1], seed=3)
    return collate_graphs([s._replace(features=feats)]), s, views, chunks, cmask


def test_text_similarity_features_carry_every_instructions_similarities():
    model = _model(cfg=SIM_CFG)
    assert model.feature_size(2) == 32 + 2 * 3 and _model().feature_size(2) == 32
    batch, _, views, chunks, cmask = _sim_batch(model, 2, seed=7)
    assert batch.features.shape == (1, 4, 32 + 6)
    want = view_chunk_similarities(views, torch.ones(4, 5, dtype=torch.bool), chunks, cmask)
    assert torch.allclose(batch.features[0, :, 32:], want.reshape(4, 6))
    out = model.encode_views(
        torch.zeros(0, 3, 24), torch.zeros(0, 3, dtype=torch.bool), torch.zeros(0, 3), chunks, cmask
    )
    assert out.shape == (0, 38)


def test_text_similarity_scores_follow_the_instruction_index_and_need_it():
    model = _model(cfg=SIM_CFG)
    batch, s, _, chunks, cmask = _sim_batch(model, 2, seed=7)
    words, wmask = _words(model, 1, [6], seed=1)
    o0 = model(words, wmask, batch, torch.tensor([0]))
    o1 = model(words, wmask, batch, torch.tensor([1]))  # the same words, the other chunks
    assert not torch.allclose(o0.logits, o1.logits)
    assert not torch.allclose(o0.logits[:, 0], o1.logits[:, 0])  # STOP reads them too
    with pytest.raises(ValueError, match="instruction_index"):
        model(words, wmask, batch)
    with pytest.raises(ValueError, match="instruction_index"):
        model(words, wmask, batch, torch.tensor([2]))
    with pytest.raises(ValueError, match="graph.features"):  # features without similarities
        model(words, wmask, collate_graphs([s]), torch.tensor([0]))
    with pytest.raises(ValueError, match="chunks"):
        model.encode_views(
            torch.randn(1, 5, 24), torch.ones(1, 5, dtype=torch.bool), torch.zeros(1, 5)
        )
    with pytest.raises(ValueError, match="chunks"):
        _model().encode_views(
            torch.randn(1, 5, 24),
            torch.ones(1, 5, dtype=torch.bool),
            torch.zeros(1, 5),
            chunks,
            cmask,
        )
