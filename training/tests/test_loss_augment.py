import inspect

import numpy as np
import torch

from plyfollow_train import augment as aug_mod
from plyfollow_train.augment import AugmentConfig, augment, roto_translate
from plyfollow_train.loss import PlyLoss


def test_loss_by_hand():
    pred = torch.tensor([[0.1, 0.2, -0.3, 0.4, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
    target = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.5], [0.0, 0.5, 0.0, -0.2, 1.0]])
    # sample 0: lin 0.01 + 0.04 + 0.09 = 0.14, ang 0.16 + 0.25 = 0.41
    # sample 1: lin 0.25, ang 0.04
    alpha, beta = 2.0, 0.5
    want = ((alpha * 0.14 + beta * 0.41) + (alpha * 0.25 + beta * 0.04)) / 2
    got = PlyLoss(alpha, beta)(pred, target).item()
    assert abs(got - want) < 1e-6
    # physical: errors scaled by the envelope's half-range first
    scale = [0.1, 0.1, 0.1, 0.5, 0.5]
    want_phys = ((alpha * 0.14 * 0.01 + beta * 0.41 * 0.25) + (alpha * 0.25 * 0.01 + beta * 0.04 * 0.25)) / 2
    assert abs(PlyLoss(alpha, beta, "physical", scale)(pred, target).item() - want_phys) < 1e-7


def ramp(b=1, h=32, w=32):
    """Depth growing left → right, a missing block in one corner."""
    x = torch.linspace(0.5, 1.5, w).repeat(b, 1, h, 1).clone()
    x[:, :, :6, :6] = 0
    return x


def _halves_mean(y, dim):
    n = y.shape[dim]
    a, b = y.narrow(dim, 0, n // 3), y.narrow(dim, n - n // 3, n // 3)
    m = lambda t: (t * (t > 0)).sum((1, 2, 3)) / (t > 0).sum((1, 2, 3))  # noqa: E731
    return m(a), m(b)


def test_no_flip_ever():
    strong = AugmentConfig(max_rotation_deg=5, max_shift_px=4, max_pepper=0.05, max_poisson_std_1m_m=0.005)
    g = torch.Generator().manual_seed(0)
    lr = ramp(64)                      # depth grows left → right
    tb = ramp(64).transpose(2, 3)      # depth grows top → bottom
    for _ in range(10):
        left, right = _halves_mean(augment(lr, strong, g), 3)
        assert bool((left < right).all()), "an image came out mirrored left/right"
        top, bottom = _halves_mean(augment(tb, strong, g), 2)
        assert bool((top < bottom).all()), "an image came out mirrored top/bottom"
    src = inspect.getsource(aug_mod)
    assert "flip(" not in src and "[::-1]" not in src


def test_noise_keeps_zeros_zero_and_valid_valid():
    x = ramp(16)
    g = torch.Generator().manual_seed(1)
    y = augment(x, AugmentConfig(0, 0, 0.0, 0.005), g)  # Poisson only
    assert bool((y[x == 0] == 0).all()) and bool((y[x > 0] > 0).all())
    d = (y - x)[x > 0]
    assert 0 < d.abs().mean() < 0.02
    y = augment(x, AugmentConfig(0, 0, 0.05, 0.005), g)  # + pepper
    assert bool((y[x == 0] == 0).all())
    frac = ((y == 0) & (x > 0)).float().mean().item()
    assert 0 < frac < 0.05


def test_poisson_std_grows_with_depth():
    near = torch.full((1, 1, 64, 64), 0.5)
    far = torch.full((1, 1, 64, 64), 2.0)
    g = torch.Generator().manual_seed(2)
    cfg = AugmentConfig(0, 0, 0, 0.004)
    sn = torch.stack([augment(near, cfg, g) - near for _ in range(20)]).std()
    sf = torch.stack([augment(far, cfg, g) - far for _ in range(20)]).std()
    assert sf > 1.5 * sn


def test_roto_translation_never_blends():
    x = ramp(8)
    g = torch.Generator().manual_seed(3)
    y = augment(x, AugmentConfig(5, 4, 0, 0), g)
    allowed = torch.cat([x.unique(), torch.zeros(1)])
    assert bool(torch.isin(y, allowed).all()), "a pixel is a blend of input pixels"
    # an integer shift is an exact shift
    s = roto_translate(x[:1], torch.zeros(1), torch.tensor([[2.0, 0.0]]))
    np.testing.assert_array_equal(s[0, 0, :, 2:].numpy(), x[0, 0, :, :-2].numpy())
    assert bool((s[0, 0, :, :2] == 0).all())


def test_augment_is_deterministic_given_the_seed():
    x = ramp(4)
    a = augment(x, AugmentConfig(), torch.Generator().manual_seed(5))
    b = augment(x, AugmentConfig(), torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
