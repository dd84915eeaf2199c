"""Decoders that turn cached video features + a text embedding into per-pixel affordance logits.

`adaln` follows DiT's adaLN-Zero block (facebookresearch/DiT models.py): the projected text
embedding regresses per-block shift, scale and gate; modulation and output layers start at zero,
so every block is the identity at initialisation. `cross_attn` is the paper's ablation: video
tokens attend to a few tokens made from the text embedding, and a cross-attention readout
(`TextReadout`) scores each output pixel's query against the text. Both end in an output head
(`HEADS`, chosen by `model.head`): `linear` is DiT's per-token unpatchify; `blend` maps each
token to a block twice the patch wide and overlap-adds the blocks under a tent window, so
neighbouring tokens blend and the token grid leaves no seams in the map; `skip` upsamples the
coarse tokens with the finest stored feature stage.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sincos_2d(h: int, w: int, dim: int, device=None) -> torch.Tensor:
    """(h*w, dim) fixed 2D sine-cosine position embedding (DiT/MAE style)."""
    assert dim % 4 == 0, f"dim ({dim}) must be divisible by 4"
    omega = 1.0 / (10000 ** (torch.arange(dim // 4, dtype=torch.float32, device=device) / (dim // 4)))
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float32, device=device),
        torch.arange(w, dtype=torch.float32, device=device), indexing="ij",
    )
    out = [torch.sin(ys.reshape(-1, 1) * omega), torch.cos(ys.reshape(-1, 1) * omega),
           torch.sin(xs.reshape(-1, 1) * omega), torch.cos(xs.reshape(-1, 1) * omega)]
    return torch.cat(out, dim=1)


class Mlp(nn.Module):
    """Linear-GELU-Linear."""

    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class FeatureEmbed(nn.Module):
    """Project every feature stage to `dim` on one token grid, sum, and add positions.

    tokens="fine": tokens on the finest stage's grid, coarser stages bilinearly upsampled.
    tokens="coarse": tokens on the coarsest stage's grid; a finer stage r times as fine is folded
    into it by an r x r convolution of stride r (space-to-depth followed by a 1x1 projection, in
    one op), so its detail stays in the channels at 1/r^2 the tokens.
    """

    def __init__(self, channels: list[int], dim: int, grids: list | None = None, tokens: str = "fine"):
        super().__init__()
        if tokens not in ("fine", "coarse"):
            raise ValueError(f"tokens {tokens!r}; choose 'fine' or 'coarse'")
        grids = [tuple(g) for g in grids] if grids else None
        self.tokens = tokens
        self.fold = []
        if tokens == "coarse":
            if grids is None:
                raise ValueError("tokens='coarse' needs the feature grids")
            gh = grids[-1][0]
            self.fold = [g[0] // gh if g[0] % gh == 0 else 0 for g in grids]
            if 0 in self.fold:
                raise ValueError(f"feature grids {grids} are not integer multiples of the coarsest")
        factors = self.fold or [1] * len(channels)
        self.proj = nn.ModuleList(nn.Conv2d(c, dim, r, stride=r) for c, r in zip(channels, factors))
        self.norm = nn.LayerNorm(dim)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        h, w = self.grid(feats)
        x = 0
        for proj, f in zip(self.proj, feats):
            y = proj(f)  # (N, D, h_k / r, w_k / r)
            if y.shape[-2:] != (h, w):
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
            x = x + y
        x = x.flatten(2).transpose(1, 2)  # (N, h*w, D)
        return self.norm(x) + sincos_2d(h, w, x.shape[-1], x.device)

    def grid(self, feats) -> tuple[int, int]:
        return token_grid([f.shape[-2:] for f in feats], self.tokens)


class TextProjection(nn.Module):
    """MLP from the text encoder's width (1152 SigLIP 2, 384 MiniLM, 1 none) to the decoder's.

    The prompt embedding is first standardised with fixed statistics of the training prompts
    (`set_prompt_stats`, saved with the weights): the six prompts share one template, so their
    raw sentence embeddings are near-parallel (MiniLM: cosine 0.64-1.0) and what tells the pairs
    apart is a small residual, which standardising brings to the scale of the rest
    (docs/training.md measures both).
    """

    def __init__(self, text_dim: int, hidden: int, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(text_dim, hidden), nn.SiLU(), nn.Linear(hidden, dim))
        self.register_buffer("prompt_mean", torch.zeros(text_dim))
        self.register_buffer("prompt_scale", torch.ones(()))

    @torch.no_grad()
    def set_prompt_stats(self, prompts: torch.Tensor) -> None:
        """Centre on the mean of the distinct prompts (P, text_dim) and scale by their mean
        per-dimension spread (left at 1 when the prompts do not vary, e.g. text encoder none)."""
        prompts = prompts.to(self.prompt_mean)
        self.prompt_mean.copy_(prompts.mean(0))
        spread = prompts.std(0).mean() if len(prompts) > 1 else prompts.new_zeros(())
        self.prompt_scale.fill_(float(spread) if float(spread) > 1e-8 else 1.0)

    def forward(self, t):
        return self.mlp((t - self.prompt_mean) / self.prompt_scale)  # (N, D)


class AdaLNBlock(nn.Module):
    """DiT block with adaptive layer norm zero (adaLN-Zero) conditioning."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x, c):
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(c).chunk(6, dim=1)
        h = modulate(self.norm1(x), shift_msa, scale_msa)
        x = x + gate_msa.unsqueeze(1) * self.attn(h, h, h, need_weights=False)[0]  # (N, L, D)
        x = x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))
        return x


class AdaLNFinal(nn.Module):
    """DiT final layer: adaLN then a linear map to patch*patch logits per token."""

    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(dim, patch * patch)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x, c):
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm(x), shift, scale))


class SkipHead(nn.Module):
    """Output head that upsamples the coarse tokens with the finest stored feature stage (a U-Net skip).

    The tokens (N, h*w, D) are pixel-shuffled to the finest stage's grid (r = its grid / the
    token grid: 14x14 / 7x7 = 2), added to a 1x1 projection of that stage's features, normalised,
    modulated by the conditioning vector when there is one (adaLN, zero-initialised), mixed by a
    3x3 convolution, and mapped per cell to (patch / r)^2 logits, pixel-shuffled to the output
    (h*patch, w*patch). The logit layer starts at zero (zero logits, as the linear head's).
    """

    def __init__(self, dim: int, skip_channels: int, factor: int, patch: int, hidden: int, cond: bool):
        super().__init__()
        if patch % factor:
            raise ValueError(f"model.patch {patch} is not a multiple of the skip stage's factor {factor}")
        self.factor, self.sub = factor, patch // factor
        self.up = nn.Linear(dim, hidden * factor * factor)
        self.skip = nn.Conv2d(skip_channels, hidden, 1)
        self.norm = nn.LayerNorm(hidden, elementwise_affine=not cond, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * hidden)) if cond else None
        self.conv = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.out = nn.Conv2d(hidden, self.sub * self.sub, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        if cond:
            nn.init.zeros_(self.adaLN_modulation[-1].weight)
            nn.init.zeros_(self.adaLN_modulation[-1].bias)

    def forward(self, x, h: int, w: int, skip: torch.Tensor, c=None):
        n, r = x.shape[0], self.factor
        y = self.up(x).transpose(1, 2).reshape(n, -1, h, w)              # (N, hid*r*r, h, w)
        y = F.pixel_shuffle(y, r) if r > 1 else y                        # (N, hid, h*r, w*r)
        y = (y + self.skip(skip)).permute(0, 2, 3, 1)                    # (N, H, W, hid)
        y = self.norm(y)
        if self.adaLN_modulation is not None:
            shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
            y = y * (1 + scale[:, None, None]) + shift[:, None, None]
        y = F.gelu(self.conv(y.permute(0, 3, 1, 2)))                     # (N, hid, H, W)
        y = self.out(y)                                                  # (N, sub*sub, H, W)
        return F.pixel_shuffle(y, self.sub)[:, 0] if self.sub > 1 else y[:, 0]  # (N, H*sub, W*sub)


class CrossAttnBlock(nn.Module):
    """Pre-norm transformer block: self-attention, cross-attention to text tokens, MLP.

    The text tokens are layer-normalised too (keys and values), and the decoder zero-initialises
    every residual branch's output projection, so each block starts as the identity, as
    adaLN-Zero's do; without them the ablation ignored the prompt (docs/localisation.md)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.cross = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_ctx = nn.LayerNorm(dim)

    def forward(self, x, ctx):
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        ctx = self.norm_ctx(ctx)  # the text tokens on the scale of the normalised video tokens
        x = x + self.cross(self.norm2(x), ctx, ctx, need_weights=False)[0]  # (N, L, D)
        return x + self.mlp(self.norm3(x))


READOUT_WIDTH = 32  # query/key width of the cross-attention readout (docs/localisation.md compares widths)


class TextReadout(nn.Module):
    """Cross-attention readout: logits from the video tokens' queries scored against the text.

    Each token (N, L, D) regresses one `width`-wide query per output pixel of its patch; the text
    tokens (N, K, D) are layer-normalised and projected to keys, averaged over the K tokens; the
    logit of a pixel is the scaled dot product of its query with that key (the score an attention
    layer would softmax). The prompt so enters the output multiplicatively, as adaLN's final
    shift/scale does, instead of only as the additive cross-attention update of the blocks, which
    the decoder learnt to ignore. The key projection starts at zero: zero logits at init.
    """

    def __init__(self, dim: int, patch: int, width: int):
        super().__init__()
        self.patch, self.width = patch, width
        self.query = nn.Linear(dim, patch * patch * width)
        self.norm_ctx = nn.LayerNorm(dim)
        self.key = nn.Linear(dim, width)
        nn.init.zeros_(self.key.weight)
        nn.init.zeros_(self.key.bias)

    def forward(self, x, ctx):
        k = self.key(self.norm_ctx(ctx)).mean(1)                                   # (N, E)
        # q . k with q = W x + b, associated as x . (W^T k) + b . k: the per-pixel queries
        # (N, L, p*p, E) are never formed (about a 20th of the multiply-adds at the default sizes).
        pp = self.patch * self.patch
        w = self.query.weight.reshape(pp, self.width, -1)                          # (p*p, E, D)
        m = torch.einsum("ped,ne->npd", w, k)                                      # (N, p*p, D)
        c = k @ self.query.bias.reshape(pp, self.width).T                          # (N, p*p)
        return (torch.einsum("nld,npd->nlp", x, m) + c[:, None]) / self.width ** 0.5  # (N, L, p*p)


HEADS = ("linear", "blend", "skip")


def tent_window(patch: int) -> torch.Tensor:
    """(2p * 2p,) separable tent over a block two patches wide: blocks placed a patch apart sum to
    1 at every pixel, so a map whose tokens all say the same logit is that logit everywhere."""
    i = torch.arange(2 * patch, dtype=torch.float32)
    w = 1 - (i + 0.5 - patch).abs() / patch
    return (w[:, None] * w[None, :]).reshape(-1)


class _Decoder(nn.Module):
    """`head`: `linear` maps each token to patch x patch logits (DiT's unpatchify); `blend` to
    2patch x 2patch logits overlap-added under `tent_window` (`blend_blocks`); `skip` is
    `SkipHead` (upsampling with the finest stored stage). Checkpoints without the argument were
    written with the linear head."""

    def __init__(self, feat_channels, text_dim, dim=128, depth=3, heads=4, mlp_ratio=2.0,
                 text_hidden=256, patch=4, feat_grids=None, tokens="fine", head="linear"):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose one of {list(HEADS)}")
        if head == "blend" and patch % 2:
            raise ValueError(f"model.patch {patch}: the blend head needs an even patch")
        self.patch, self.head_kind = patch, head
        # logits per token side: the blend head's blocks overlap their neighbours by half
        self.block = 2 * patch if head == "blend" else patch
        if head == "blend":
            self.register_buffer("window", tent_window(patch), persistent=False)
        self.embed = FeatureEmbed(list(feat_channels), dim, feat_grids, tokens)
        self.text = TextProjection(text_dim, text_hidden, dim)
        self.skip_head = None
        if head == "skip":
            factor = self.embed.fold[0] if self.embed.fold else 1  # finest stage's grid / token grid
            self.skip_head = SkipHead(dim, int(feat_channels[0]), factor, patch, max(16, dim // 2),
                                      cond=self.conditions_head)

    conditions_head = False

    def skip_output(self, x, h, w, feats, c=None):
        return self.skip_head(x, h, w, feats[0], c)  # (N, h*patch, w*patch)

    def unpatchify(self, x, h, w):
        """(N, h*w, block^2) per-token logits -> (N, h*p, w*p): blocks side by side (linear,
        skip) or overlap-added (blend)."""
        if self.head_kind == "blend":
            return self.blend_blocks(x, h, w)
        p = self.patch
        x = x.reshape(x.shape[0], h, w, p, p).permute(0, 1, 3, 2, 4)
        return x.reshape(x.shape[0], h * p, w * p)  # (N, h*p, w*p)

    def blend_blocks(self, x, h, w):
        """Each token's 2p x 2p block, weighted by the tent, added at its place a patch apart
        (F.fold; a half patch of padding keeps the map h*p x w*p), divided by the windows' sum
        (1 inside, less at the map's border)."""
        p, k = self.patch, self.block
        fold = lambda cols: F.fold(cols, (h * p, w * p), kernel_size=k, stride=p, padding=p // 2)  # noqa: E731
        out = fold((x * self.window.to(x.dtype)).transpose(1, 2))          # (N, 1, h*p, w*p)
        cover = fold(self.window.to(x.dtype)[None, :, None].expand(1, k * k, h * w))  # (1, 1, h*p, w*p)
        return (out / cover)[:, 0]


class AdaLNDecoder(_Decoder):
    """The paper's decoder: text-conditioned adaLN-Zero transformer over video feature tokens."""

    conditions_head = True

    def __init__(self, feat_channels, text_dim, dim=128, depth=3, heads=4, mlp_ratio=2.0,
                 text_hidden=256, patch=4, feat_grids=None, tokens="fine", head="linear"):
        super().__init__(feat_channels, text_dim, dim, depth, heads, mlp_ratio, text_hidden, patch,
                         feat_grids, tokens, head)
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.final = AdaLNFinal(dim, self.block) if head in ("linear", "blend") else None
        self.initialize_weights()

    def initialize_weights(self):
        # adaLN-Zero (DiT models.py): zero the modulation and output layers.
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        if self.final is not None:
            nn.init.zeros_(self.final.adaLN_modulation[-1].weight)
            nn.init.zeros_(self.final.adaLN_modulation[-1].bias)
            nn.init.zeros_(self.final.linear.weight)
            nn.init.zeros_(self.final.linear.bias)

    def forward(self, feats: list[torch.Tensor], text: torch.Tensor) -> torch.Tensor:
        h, w = self.embed.grid(feats)
        x = self.embed(feats)          # (N, h*w, D)
        c = self.text(text)            # (N, D)
        for block in self.blocks:
            x = block(x, c)            # (N, h*w, D)
        if self.skip_head is not None:
            return self.skip_output(x, h, w, feats, c)  # (N, h*p, w*p) logits
        x = self.final(x, c)           # (N, h*w, block^2)
        return self.unpatchify(x, h, w)  # (N, h*p, w*p) logits


class CrossAttnDecoder(_Decoder):
    """Ablation: video tokens cross-attend to `text_tokens` tokens made from the text embedding.

    The logits are the output head's plus a cross-attention readout (`TextReadout`: per-pixel
    queries from the tokens against a key from the text tokens), which gives the prompt a
    multiplicative path to every pixel; without it the decoder ignored the prompt
    (docs/localisation.md)."""

    def __init__(self, feat_channels, text_dim, dim=128, depth=3, heads=4, mlp_ratio=2.0,
                 text_hidden=256, patch=4, feat_grids=None, tokens="fine", head="linear", text_tokens=4):
        super().__init__(feat_channels, text_dim, dim, depth, heads, mlp_ratio, text_hidden, patch,
                         feat_grids, tokens, head)
        self.text_tokens = text_tokens
        self.text = TextProjection(text_dim, text_hidden, dim * text_tokens)
        self.blocks = nn.ModuleList(CrossAttnBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, self.block * self.block) if head in ("linear", "blend") else None
        # the same query parameters whatever the head: a blend block has 4x the pixels, a quarter the width
        self.readout = TextReadout(dim, self.block, READOUT_WIDTH * patch * patch // (self.block * self.block))
        self.initialize_weights()

    def initialize_weights(self):
        if self.head is not None:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        for block in self.blocks:  # zero residual branches: every block starts as the identity
            for lin in (block.attn.out_proj, block.cross.out_proj, block.mlp.fc2):
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, feats: list[torch.Tensor], text: torch.Tensor) -> torch.Tensor:
        h, w = self.embed.grid(feats)
        x = self.embed(feats)                                          # (N, h*w, D)
        ctx = self.text(text).reshape(text.shape[0], self.text_tokens, -1)  # (N, K, D)
        for block in self.blocks:
            x = block(x, ctx)
        x = self.norm(x)
        scores = self.readout(x, ctx)                                  # (N, h*w, p*p)
        if self.skip_head is not None:
            return self.skip_output(x, h, w, feats) + self.unpatchify(scores, h, w)  # (N, h*p, w*p)
        return self.unpatchify(self.head(x) + scores, h, w)            # (N, h*p, w*p)


DECODERS = {
    "adaln": AdaLNDecoder,
    "cross_attn": CrossAttnDecoder,
}


def build_decoder(decoder: str, **kwargs) -> nn.Module:
    if decoder not in DECODERS:
        raise ValueError(f"unknown decoder {decoder!r}; choose one of {sorted(DECODERS)}")
    return DECODERS[decoder](**kwargs)


def token_grid(feat_grids, tokens: str) -> tuple[int, int]:
    """The decoder's token grid: the coarsest stored stage's (tokens coarse) or the finest's (fine)."""
    return tuple(int(v) for v in feat_grids[-1 if tokens == "coarse" else 0])


def output_size(feat_grids, tokens: str, patch: int) -> tuple[int, int]:
    """The decoder's logit map (height, width): its token grid times `patch` output pixels per token."""
    gh, gw = token_grid(feat_grids, tokens)
    return gh * patch, gw * patch


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def soft_iou_loss(logits, target, eps: float = 1e-6):
    """1 - soft IoU between sigmoid(logits) and the target heatmap, per sample, averaged."""
    p = torch.sigmoid(logits).flatten(1)
    g = target.flatten(1)
    inter = (p * g).sum(1)
    union = p.sum(1) + g.sum(1) - inter
    return (1 - (inter + eps) / (union + eps)).mean()


def spatial_ce_loss(logits, target):
    """Cross-entropy of the target heatmap, normalised to sum 1, against the softmax of the
    logits over the pixels, per sample, averaged: a term that rewards putting the mass where the
    target is rather than scoring each pixel on its own (as CenterNet-style and saliency models
    train their maps). Its minimum is the target's entropy, not 0."""
    g = target.flatten(1)
    g = g / g.sum(1, keepdim=True).clamp_min(1e-12)
    return -(g * F.log_softmax(logits.flatten(1), dim=1)).sum(1).mean()


def heatmap_loss(logits, target, weights):
    """The paper's BCE + soft-IoU loss, plus the spatial cross-entropy, weighted by `weights`
    (a `config.LossConfig`: params `loss`)."""
    loss = (weights.bce * F.binary_cross_entropy_with_logits(logits, target)
            + weights.soft_iou * soft_iou_loss(logits, target))
    return loss + weights.spatial_ce * spatial_ce_loss(logits, target) if weights.spatial_ce else loss

