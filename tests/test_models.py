"""Decoder shapes, adaLN-Zero identity, gradients, overfitting, determinism, checkpoints."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import cfg_of, repo_params

from affordtissue.config import LossConfig
from affordtissue.data.cache import CachedData, predict_logits
from affordtissue.data.samples import SampleIndex
from affordtissue.data.targets import gaussian_heatmap
from affordtissue.model.checkpoint import load_checkpoint, save_checkpoint
from affordtissue.model.decoders import (
    DECODERS,
    HEADS,
    build_decoder,
    count_parameters,
    heatmap_loss,
    output_size,
    spatial_ce_loss,
    token_grid,
)
from affordtissue.pipeline.train import train_decoder

PAPER_LOSS = LossConfig(bce=1.0, soft_iou=1.0, spatial_ce=0.0)

torch.set_num_threads(1)
TINY = dict(dim=32, depth=2, heads=2, mlp_ratio=2.0, text_hidden=32, patch=4)
# (channels, grids) of the stores' feature stages at 112x112 (2C: mean over time + last step):
# swin3d_t [2, 3], r3d_18 [3, 4], pixels [0, 1] (8 frames x RGB).
VISION = {"swin3d_t": ([384, 768], [14, 7]), "r3d_18": ([512, 1024], [14, 7]), "pixels": ([24, 24], [14, 7])}
TEXT = {"siglip2": 1152, "minilm": 384, "none": 1}


def feats_for(channels, grids, n=2):
    return [torch.randn(n, c, g, g) for c, g in zip(channels, grids)]


@pytest.mark.parametrize("head", HEADS)
@pytest.mark.parametrize("decoder", sorted(DECODERS))
@pytest.mark.parametrize("vision", sorted(VISION))
@pytest.mark.parametrize("text", sorted(TEXT))
def test_output_shape_every_encoder_combination(decoder, vision, text, head):
    channels, grids = VISION[vision]
    model = build_decoder(decoder, feat_channels=channels, feat_grids=[[g, g] for g in grids],
                          text_dim=TEXT[text], **dict(TINY, patch=8, tokens="coarse", head=head))
    out = model(feats_for(channels, grids), torch.randn(2, TEXT[text]))
    assert out.shape == (2, 56, 56)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_coarse_tokens_fold_finer_stages(decoder):
    model = build_decoder(decoder, feat_channels=[192, 384], feat_grids=[[14, 14], [7, 7]], text_dim=8,
                          **dict(TINY, patch=8, tokens="coarse"))
    assert model.embed.proj[0].kernel_size == model.embed.proj[0].stride == (2, 2)
    feats = [torch.randn(2, 192, 14, 14), torch.randn(2, 384, 7, 7)]
    out = model(feats, torch.randn(2, 8))
    assert out.shape == (2, 56, 56)
    # Space-to-depth: one cell of the 14x14 stage reaches exactly the 7x7 token it folds into.
    with torch.no_grad():
        before = model.embed.proj[0](feats[0])
        moved = feats[0].clone()
        moved[:, :, 9, 4] += 1.0
        changed = (model.embed.proj[0](moved) - before).abs().sum(dim=(0, 1)) > 0
    assert changed.nonzero().tolist() == [[4, 2]]
    with pytest.raises(ValueError, match="integer multiples"):
        build_decoder(decoder, feat_channels=[8, 8], feat_grids=[[10, 10], [7, 7]], text_dim=8,
                      **dict(TINY, tokens="coarse"))


def test_adaln_zero_blocks_start_as_identity():
    model = build_decoder("adaln", feat_channels=[16], text_dim=8, **TINY)
    x = torch.randn(3, 49, TINY["dim"])
    c = torch.randn(3, TINY["dim"])
    for block in model.blocks:
        assert torch.equal(block(x, c), x)
    # and the output layer starts at zero logits
    assert torch.count_nonzero(model([torch.randn(3, 16, 7, 7)], torch.randn(3, 8))) == 0


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_every_trainable_parameter_gets_a_gradient(decoder):
    model = build_decoder(decoder, feat_channels=[16, 32], text_dim=8, **TINY)
    feats = [torch.randn(2, 16, 8, 8), torch.randn(2, 32, 4, 4)]
    target = torch.rand(2, 32, 32)
    heatmap_loss(model(feats, torch.randn(2, 8)), target, PAPER_LOSS).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_skip_head_gradients_reach_every_parameter(decoder):
    """Zero-initialised layers pass no gradient at the first step; after a few steps every
    trainable parameter has a non-zero gradient (the skip head's included)."""
    torch.manual_seed(0)
    model = build_decoder(decoder, feat_channels=[16, 32], feat_grids=[[14, 14], [7, 7]], text_dim=8,
                          **dict(TINY, patch=8, tokens="coarse", head="skip"))
    feats = [torch.randn(4, 16, 14, 14), torch.randn(4, 32, 7, 7)]
    text, target = torch.randn(4, 8), torch.rand(4, 56, 56)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        heatmap_loss(model(feats, text), target, PAPER_LOSS).backward()
        opt.step()
    zero = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not zero
    assert model.final is None if decoder == "adaln" else model.head is None  # no unused linear head


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_skip_head_starts_at_zero_logits_and_reads_the_fine_stage(decoder):
    model = build_decoder(decoder, feat_channels=[16, 32], feat_grids=[[14, 14], [7, 7]], text_dim=8,
                          **dict(TINY, patch=8, tokens="coarse", head="skip"))
    feats = [torch.randn(2, 16, 14, 14), torch.randn(2, 32, 7, 7)]
    assert torch.count_nonzero(model(feats, torch.randn(2, 8))) == 0
    assert model.skip_head.factor == 2 and model.skip_head.sub == 4
    # Through the skip, a change in one 14x14 cell of the finest stage reaches only the output
    # pixels around it (one 3x3 convolution: the 3x3 cells about it, 4x4 pixels each).
    head = model.skip_head
    torch.nn.init.normal_(head.out.weight)
    tokens, c = torch.randn(2, 49, TINY["dim"]), torch.zeros(2, TINY["dim"])
    with torch.no_grad():
        before = head(tokens, 7, 7, feats[0], c)
        moved = feats[0].clone()
        moved[:, :, 6, 6] += 5.0
        changed = (head(tokens, 7, 7, moved, c) - before).abs().sum(0) > 0
    ys, xs = changed.nonzero(as_tuple=True)
    assert ys.min() >= 20 and ys.max() < 32 and xs.min() >= 20 and xs.max() < 32
    with pytest.raises(ValueError, match="multiple"):
        build_decoder(decoder, feat_channels=[16, 32], feat_grids=[[14, 14], [7, 7]], text_dim=8,
                      **dict(TINY, patch=5, tokens="coarse", head="skip"))


def test_cross_attn_blocks_start_as_identity():
    """The cross-attention ablation's residual branches start at zero (as adaLN-Zero's gates):
    without it the ungated blocks diverged at the shared lr (docs/localisation.md)."""
    model = build_decoder("cross_attn", feat_channels=[16], text_dim=8, **TINY)
    x, ctx = torch.randn(3, 49, TINY["dim"]), torch.randn(3, 4, TINY["dim"])
    for block in model.blocks:
        assert torch.equal(block(x, ctx), x)


@pytest.mark.parametrize("head", HEADS)
def test_cross_attn_readout_starts_at_zero_and_scores_the_prompt(head):
    """The cross-attention readout (TextReadout): zero logits at init, its key layer gets a
    gradient at the first step, and once trained the prompt changes the logits token by token
    (a query-key score, not one per-prompt offset added to every pixel)."""
    torch.manual_seed(0)
    model = build_decoder("cross_attn", feat_channels=[16, 32], feat_grids=[[14, 14], [7, 7]], text_dim=8,
                          **dict(TINY, patch=8, tokens="coarse", head=head))
    feats, text = [torch.randn(2, 16, 14, 14), torch.randn(2, 32, 7, 7)], torch.randn(2, 8)
    out = model(feats, text)
    assert out.shape == (2, 56, 56) and torch.count_nonzero(out) == 0
    heatmap_loss(out, torch.rand(2, 56, 56), PAPER_LOSS).backward()
    assert model.readout.key.weight.grad.abs().sum() > 0
    readout = model.readout
    torch.nn.init.normal_(readout.key.weight)
    x = torch.randn(1, 49, TINY["dim"])
    a, b = torch.randn(1, 4, TINY["dim"]), torch.randn(1, 4, TINY["dim"])
    with torch.no_grad():
        sa, sb = readout(x, a), readout(x, b)
        pp = model.block ** 2  # the output pixels of a token's block (a patch; two for blend)
        assert sa.shape == (1, 49, pp)
        # the associated form equals the attention score of the explicit per-pixel queries
        q = readout.query(x).reshape(1, 49, pp, readout.width)
        k = readout.key(readout.norm_ctx(a)).mean(1)
        assert torch.allclose(sa, torch.einsum("nlpe,ne->nlp", q, k) / readout.width ** 0.5, atol=1e-4)
        assert (sa - sb).std() > 0.1 * (sa - sb).abs().mean()  # the change differs per pixel
        # bilinear in the query: doubling the query layer doubles every score
        readout.query.weight.mul_(2)
        readout.query.bias.mul_(2)
        assert torch.allclose(readout(x, a), 2 * sa, atol=1e-5)


@pytest.mark.parametrize("decoder", sorted(DECODERS))
def test_the_blend_head_leaves_no_token_seams(decoder):
    """blend overlap-adds 2p-wide blocks under a tent that sums to 1: tokens that all say one logit
    give that logit everywhere, and where each token says its own, the map jumps no more across a
    token boundary than inside a token; the linear head's side-by-side blocks jump only there."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from seams import seam_ratio

    torch.manual_seed(0)
    kw = dict(feat_channels=[16, 32], feat_grids=[[14, 14], [7, 7]], text_dim=8, **dict(TINY, patch=8, tokens="coarse"))
    blend, linear = build_decoder(decoder, head="blend", **kw), build_decoder(decoder, head="linear", **kw)
    assert torch.allclose(blend.unpatchify(torch.full((2, 49, 256), 1.5), 7, 7), torch.tensor(1.5))
    x = torch.randn(16, 49, 1).expand(16, 49, 256)  # each token one logit over its block
    ratio_blend = seam_ratio(torch.sigmoid(blend.unpatchify(x, 7, 7)).numpy(), 8)[2]
    ratio_linear = seam_ratio(torch.sigmoid(linear.unpatchify(x[..., :64], 7, 7)).numpy(), 8)[2]
    assert ratio_blend < 1.3 and ratio_linear > 2 * ratio_blend, (ratio_blend, ratio_linear)
    with pytest.raises(ValueError, match="even patch"):
        build_decoder(decoder, head="blend", **dict(kw, patch=7))


def test_parameter_counts_are_comparable():
    """At the sizes the ablation matrix compares them (the default model on the swin3d_t stages
    and MiniLM: 630k adaLN, 852k cross-attention with its readout)."""
    channels, grids = VISION["swin3d_t"]
    counts = {d: count_parameters(build_decoder(d, feat_channels=channels, feat_grids=[[g, g] for g in grids],
                                                text_dim=TEXT["minilm"], **cfg_of("model").__dict__))
              for d in DECODERS}
    ratio = counts["cross_attn"] / counts["adaln"]
    assert 0.6 < ratio < 1.4, counts


def tiny_data(n_train=16, n_val=6, grid=7, seed=0) -> CachedData:
    """Features whose one hot cell marks the target: a task a decoder can learn in seconds."""
    rng = np.random.default_rng(seed)
    n = n_train + n_val
    H, W, h = 56, 56, grid * 4
    cells = rng.integers(0, grid, size=(n, 2))
    feats = np.zeros((n, 8, grid, grid), np.float16)
    feats[np.arange(n), 0, cells[:, 1], cells[:, 0]] = 1
    centroids = (cells + 0.5) * (W / grid)
    heat = np.stack([gaussian_heatmap(c * h / W, 2.0, h, h) for c in centroids]).astype(np.float32)
    cols = {
        "sample_id": np.array([f"s{i}" for i in range(n)]), "split": np.array(["train"] * n_train + ["val"] * n_val),
        "view": np.zeros(n, np.int64), "pair": rng.integers(0, 6, n), "event_id": np.array([f"e{i}" for i in range(n)]),
        "t0": np.zeros(n, np.int64), "onset": np.ones(n, np.int64),
    }
    index = SampleIndex(path="mem", columns=cols, heatmaps=heat, polygons=np.zeros((n, 4, 2), np.float32),
                        centroids=centroids.astype(np.float32), sigmas=np.full(n, 8.0, np.float32),
                        frame_size=np.tile([H, W], (n, 1)).astype(np.int32),
                        frame_indices=np.zeros((n, 1), np.int32), attrs={"fingerprint": "x"})
    return CachedData(index=index, feats=[torch.from_numpy(feats)], text_table=torch.eye(6),
                      text_rows=cols["pair"], heatmaps=torch.from_numpy(heat),
                      video_attrs={"encoder": "test"}, text_attrs={"encoder": "test"})


FAST = cfg_of("train", epochs=40, batch_size=8, lr=3e-3, warmup_epochs=1, weight_decay=0.0)


@pytest.mark.parametrize("head", HEADS)
def test_tiny_batch_overfits(head):
    data = tiny_data()
    model, args, hist = train_decoder(data, "adaln", cfg_of("model", **TINY, head=head), cfg_of("loss", spatial_ce=0.0),
                                      FAST, "cpu")
    assert args["head"] == head
    first, last = hist[0]["train_loss"], min(h["train_loss"] for h in hist)
    # Soft IoU against a Gaussian target cannot reach 0 (at p == g it is 2/3), so the bound is
    # relative: the loss at zero logits (0.69 BCE + ~0.96 soft IoU) must at least halve (the
    # linear head; the skip head's deeper path, on this one-stage 7x7 task with nothing finer to
    # read, gets to 0.6 of it in these 80 steps).
    assert last < (0.5 if head == "linear" else 0.7) * first, (first, last)
    assert max(h.get("val_pck@0.1", 0) for h in hist) >= 0.8


def test_same_seed_gives_same_weights():
    data = tiny_data()
    cfg = cfg_of("train", epochs=2, batch_size=8, lr=1e-3)
    a, _, _ = train_decoder(data, "cross_attn", cfg_of("model", **TINY), cfg_of("loss"), cfg, "cpu")
    b, _, _ = train_decoder(data, "cross_attn", cfg_of("model", **TINY), cfg_of("loss"), cfg, "cpu")
    c, _, _ = train_decoder(data, "cross_attn", cfg_of("model", **TINY), cfg_of("loss"), cfg, "cpu", seed=1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_checkpoint_selection():
    from affordtissue.config import ConfigError, section
    from affordtissue.pipeline.train import selection_score

    data = tiny_data()
    cfg = dataclasses.replace(FAST, epochs=6)
    for metric in ("last", "pck@0.1", "loss"):
        model, _, hist = train_decoder(data, "adaln", cfg_of("model", **TINY), cfg_of("loss"),
                                       dataclasses.replace(cfg, select_metric=metric), "cpu")
        kept = [h for h in hist if h.get("best")][-1]
        if metric == "last":
            assert kept is hist[-1]
        else:
            key = "val_pck@0.1" if metric == "pck@0.1" else "val_loss"
            best = max(h[key] for h in hist) if metric == "pck@0.1" else min(h[key] for h in hist)
            assert kept[key] == best
        # the returned weights are the kept epoch's: they reproduce its validation loss
        rows = data.index.select("val", views=False)
        logits = predict_logits(model, data, rows, "cpu")
        lc = cfg_of("loss")
        loss = heatmap_loss(logits, data.heatmaps[torch.as_tensor(rows)], lc)
        assert float(loss) == pytest.approx(kept["val_loss"], rel=1e-5)
    assert selection_score({"epoch": 3, "train_loss": 1.0}, "pck@0.1") == -1.0  # no validation split
    with pytest.raises(ConfigError, match="select_metric"):
        bad = repo_params()
        bad["train"]["select_metric"] = "pck@01"
        section(bad, "train")


def test_checkpoint_rebuilds_and_predicts_identically(tmp_path):
    data = tiny_data()
    model, args, _ = train_decoder(data, "adaln", cfg_of("model", **TINY), cfg_of("loss"),
                                   cfg_of("train", epochs=2, batch_size=8, lr=1e-3), "cpu")
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, model, args, {"note": "test"})
    loaded, args2, meta = load_checkpoint(path)
    rows = np.arange(len(data.index))
    assert args2 == args and meta == {"note": "test"}
    assert torch.equal(predict_logits(model, data, rows, "cpu"), predict_logits(loaded, data, rows, "cpu"))
    # the prompt statistics training set travel with the weights
    assert float(loaded.text.prompt_scale) != 1.0
    assert torch.equal(loaded.text.prompt_mean, model.text.prompt_mean)


def test_prompts_are_standardised_with_the_training_prompts():
    from affordtissue.model.decoders import TextProjection

    proj = TextProjection(4, 8, 8)
    prompts = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.2, 2.0, 2.6, 4.4], [0.8, 2.3, 3.1, 3.9]])
    proj.set_prompt_stats(prompts)
    z = (prompts - proj.prompt_mean) / proj.prompt_scale
    assert torch.allclose(z.mean(0), torch.zeros(4), atol=1e-6)
    assert torch.allclose(z.std(0).mean(), torch.tensor(1.0), atol=1e-5)
    # text encoder none: one constant prompt; centred to zero, scale left at 1
    proj.set_prompt_stats(torch.ones(1, 4))
    assert float(proj.prompt_scale) == 1.0 and torch.equal(proj.prompt_mean, torch.ones(4))


def test_identical_trainings_write_identical_checkpoints(tmp_path):
    import os

    data = tiny_data()
    old = os.umask(0o022)
    try:
        for name in ("a", "b"):
            model, args, _ = train_decoder(data, "adaln", cfg_of("model", **TINY), cfg_of("loss"),
                                           cfg_of("train", epochs=2, batch_size=8, lr=1e-3), "cpu")
            save_checkpoint(tmp_path / f"{name}.safetensors", model, args,
                            {"z": 1, "a": {"y": [1, 2], "b": "x"}, "m": None})
    finally:
        os.umask(old)
    a, b = (tmp_path / f"{n}.safetensors" for n in "ab")
    assert a.read_bytes() == b.read_bytes()  # safetensors alone orders its header by a hash map
    assert (a.stat().st_mode & 0o777) == 0o644  # the umask's, not mkstemp's 0600
    assert load_checkpoint(a)[2] == {"z": 1, "a": {"y": [1, 2], "b": "x"}, "m": None}


def test_truncated_checkpoint_is_named(tmp_path):
    from affordtissue.model.checkpoint import CheckpointError

    data = tiny_data()
    model, args, _ = train_decoder(data, "adaln", cfg_of("model", **TINY), cfg_of("loss"),
                                   cfg_of("train", epochs=1, batch_size=8, lr=1e-3), "cpu")
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, model, args, {})
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="m.safetensors.*truncated|m.safetensors: weights unreadable"):
        load_checkpoint(path)


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_checkpoint(tmp_path / "nope.safetensors")


def test_spatial_ce_hand_computed():
    """spatial_ce_loss: -sum_p g_p / sum(g) * log softmax(logits)_p, per sample, averaged."""
    logits = torch.tensor([[[0.0, 1.0], [2.0, 3.0]], [[0.0, 0.0], [0.0, 0.0]]])
    target = torch.tensor([[[0.0, 0.0], [0.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]]])
    z = math.log(1 + math.e + math.e ** 2 + math.e ** 3)
    want = ((z - 3.0) + math.log(4.0)) / 2  # the one-hot pixel of sample 0; uniform vs uniform
    assert abs(float(spatial_ce_loss(logits, target)) - want) < 1e-6
    both = heatmap_loss(logits, target, LossConfig(0.0, 0.0, 0.5))
    assert abs(float(both) - 0.5 * want) < 1e-6


def test_output_size_and_loss_description():
    """The decoder's map size from the stored grids (finest first), and the loss in words."""
    grids = [[14, 14], [7, 7]]
    assert token_grid(grids, "coarse") == (7, 7) and token_grid(grids, "fine") == (14, 14)
    assert output_size(grids, "coarse", 8) == (56, 56) and output_size([[8, 12], [4, 6]], "fine", 4) == (32, 48)
    model = build_decoder("adaln", feat_channels=[4, 8], feat_grids=grids, text_dim=3, dim=16, depth=1, heads=2,
                          tokens="coarse", patch=8, head="skip")
    out = model([torch.randn(1, 4, 14, 14), torch.randn(1, 8, 7, 7)], torch.randn(1, 3))
    assert tuple(out.shape[-2:]) == output_size(grids, "coarse", 8)
    assert LossConfig(1.0, 0.5, 0.25).describe() == "1 BCE + 0.5 soft IoU + 0.25 spatial CE"
