import torch

from flip_rl.modules.blocks import (
    AdaLNZeroBlock,
    AdaLNZeroFinalLayer,
    Attention,
    PatchEmbed,
    TransformerBlock,
    fourier_point_features,
    patchify,
    sincos_embed_2d,
    unpatchify,
)


def test_attention_shapes_and_mask():
    attn = Attention(32, 4, context_dim=16)
    x, ctx = torch.randn(2, 5, 32), torch.randn(2, 7, 16)
    assert attn(x, ctx).shape == (2, 5, 32)
    # masking every key but the first makes the output independent of the other keys
    mask = torch.zeros(2, 7, dtype=torch.bool)
    mask[:, 0] = True
    ctx2 = ctx.clone()
    ctx2[:, 1:] = torch.randn(2, 6, 16)
    torch.testing.assert_close(attn(x, ctx, mask), attn(x, ctx2, mask))


def test_transformer_block_gradients():
    block = TransformerBlock(32, 4, cross_attention=True, context_dim=16)
    x = torch.randn(2, 5, 32, requires_grad=True)
    block(x, torch.randn(2, 3, 16)).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is not None for p in block.parameters())


def test_adaln_zero_block_starts_as_identity():
    block = AdaLNZeroBlock(32, 4, cond_dim=8, cross_attention=True, context_dim=16)
    x, c, ctx = torch.randn(3, 6, 32), torch.randn(3, 8), torch.randn(3, 4, 16)
    torch.testing.assert_close(block(x, c, ctx), x)
    final = AdaLNZeroFinalLayer(32, 8, 10)
    assert torch.count_nonzero(final(x, c)) == 0
    # after a gradient step the block is no longer the identity
    loss = (block(x, c, ctx) - 1).pow(2).mean()
    loss.backward()
    assert block.ada.linear.weight.grad.abs().sum() > 0


def test_patchify_roundtrip_and_embed():
    img = torch.randn(2, 3, 16, 24)
    tokens = patchify(img, 4)
    assert tokens.shape == (2, 24, 48)
    torch.testing.assert_close(unpatchify(tokens, 4, 3, 16, 24), img)
    assert PatchEmbed(3, 32, 4)(img).shape == (2, 24, 32)


def test_positional_codes():
    pe = sincos_embed_2d(4, 5, 32)
    assert pe.shape == (20, 32)
    assert torch.unique(pe, dim=0).shape[0] == 20  # every position distinct
    f = fourier_point_features(torch.tensor([[0.0, 0.0], [64.0, 64.0]]), (64, 64), 3)
    assert f.shape == (2, 2 + 12)
    torch.testing.assert_close(f[:, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
