"""The operator network (Eq. 2): spectral layer vs numpy.fft, streaming, bounds, invariance."""

import numpy as np
import pytest
import torch

from snakeop.control.nominal import shipped_nominal
from snakeop.operator.model import GaitOperator, OperatorConfig, SpectralConv, dilations_for_window, spectral_basis

torch.set_num_threads(1)


def _fft_reference(h, wr, wi, n_modes):
    """FNO layer on the even extension, with numpy.fft: h (B, S, W) -> (B, S, W)."""
    s = h.shape[1]
    ext = np.concatenate([h, h[:, -2:0:-1]], axis=1)  # N = 2(S-1), even about s=0 and s=1
    n = ext.shape[1]
    x = np.fft.rfft(ext, axis=1)
    y = np.zeros_like(x)
    y[:, :n_modes] = np.einsum("bki,kio->bko", x[:, :n_modes], wr + 1j * wi)
    return np.fft.irfft(y, n=n, axis=1)[:, :s]


@pytest.mark.parametrize("n_s,n_modes,width", [(32, 12, 8), (17, 16, 5), (40, 1, 3)])
def test_spectral_layer_matches_numpy_fft(n_s, n_modes, width):
    rng = np.random.default_rng(0)
    layer = SpectralConv(width, n_modes, n_s).double()
    wr = rng.normal(size=(n_modes, width, width))
    wi = rng.normal(size=(n_modes, width, width))
    with torch.no_grad():
        layer.weight_re.copy_(torch.tensor(wr))
        layer.weight_im.copy_(torch.tensor(wi))
    f, g = spectral_basis(n_s, n_modes)  # float64 basis, so the comparison is at 1e-10
    layer.basis_fwd = torch.tensor(f)
    layer.basis_inv = torch.tensor(g)
    h = rng.normal(size=(3, n_s, width))
    got = layer(torch.tensor(h)).detach().numpy()
    ref = _fft_reference(h, wr, wi, n_modes)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_spectral_layer_float32_matches_reference():
    rng = np.random.default_rng(1)
    layer = SpectralConv(6, 10, 32)
    h = rng.normal(size=(2, 32, 6)).astype(np.float32)
    got = layer(torch.tensor(h)).detach().numpy()
    ref = _fft_reference(h.astype(float), layer.weight_re.detach().double().numpy(),
                         layer.weight_im.detach().double().numpy(), 10)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_basis_rejects_too_many_modes():
    with pytest.raises(ValueError, match="n_modes"):
        spectral_basis(8, 8)


def _random_model(cfg, seed=0, scale=0.5):
    torch.manual_seed(seed)
    m = GaitOperator(cfg)
    with torch.no_grad():
        m.proj1.weight.normal_(0, 0.3)  # Q's hidden layer starts at zero: make it a generic net
        m.proj1.bias.normal_(0, 0.1)
        m.proj2.weight.normal_(0, scale)
        m.proj2.bias.normal_(0, scale)
    return m.eval()


def test_zero_init_gives_exactly_zero_correction():
    m = GaitOperator(OperatorConfig(width=24))
    x = torch.randn(4, 12, 32, 20) * 3
    u = m(x)
    assert u.shape == (4, 3, 32)
    assert torch.count_nonzero(u) == 0


def test_output_shape_and_bounds():
    cfg = OperatorConfig(width=24, max_delta_amplitude_rad=0.2, max_delta_phase_rad=0.3, max_delta_impedance=0.7)
    m = _random_model(cfg, scale=50.0)
    u = m(torch.randn(5, 12, 32, 20) * 10).detach()
    assert u.shape == (5, 3, 32)
    b = torch.tensor(cfg.bounds)[None, :, None]
    assert torch.all(u.abs() <= b)
    # large pre-activations actually reach the bounds (the bound is not just loose)
    assert torch.all(u.abs().amax(dim=(0, 2)) > 0.99 * b[0, :, 0])
    np.testing.assert_allclose(m(torch.zeros(1, 12, 32, 20)).shape, (1, 3, 32))


@pytest.mark.parametrize("width", [24, 48])
def test_streaming_equals_full_window(width):
    cfg = OperatorConfig(width=width, window=20)
    m = _random_model(cfg, seed=3)
    rng = np.random.default_rng(4)
    seq = torch.tensor(rng.normal(size=(2, 12, 32, 47)), dtype=torch.float32)
    state = m.init_state(batch=2)
    with torch.no_grad():
        for t in range(seq.shape[-1]):
            u, state = m.step(seq[..., t], state)
            if t + 1 >= cfg.window:
                ref = m(seq[..., t + 1 - cfg.window:t + 1])
                torch.testing.assert_close(u, ref, atol=2e-6, rtol=1e-5)
            elif t + 1 == 7:  # before the window fills, streaming == zero-padded window
                pad = torch.zeros(2, 12, 32, cfg.window)
                pad[..., -7:] = seq[..., :7]
                torch.testing.assert_close(u, m(pad), atol=2e-6, rtol=1e-5)


def test_causal_temporal_encoder_ignores_nothing_in_receptive_field_and_nothing_outside():
    cfg = OperatorConfig(width=8, window=20, temporal_dilations=(1, 2, 4), temporal_kernel=3)
    m = _random_model(cfg)
    x = torch.randn(1, 12, 32, 20)
    base = m(x)
    rf = cfg.receptive_field  # 15
    x2 = x.clone()
    x2[..., : 20 - rf] += 5.0  # older than the receptive field: no effect
    assert torch.equal(m(x2), base)
    x3 = x.clone()
    x3[..., 20 - rf] += 5.0  # oldest tick inside it: an effect
    assert (m(x3) - base).abs().max() > 1e-6


def test_discretisation_invariance():
    # model defined with a continuous basis: the same smooth field on S=33 and S=65
    cfg = OperatorConfig(width=16, n_s=33, n_modes=8)
    m = _random_model(cfg, scale=0.3)
    rng = np.random.default_rng(5)
    coef = rng.normal(size=(12, 4, 20))

    def field(n):
        s = np.linspace(0, 1, n)
        basis = np.stack([np.cos(np.pi * k * s) for k in range(4)])  # (4, S)
        return torch.tensor(np.einsum("ckt,ks->cst", coef, basis)[None], dtype=torch.float32)

    with torch.no_grad():
        u33 = m(field(33))[0].numpy()
        u65 = m(field(65))[0].numpy()
    err = np.abs(u33 - u65[:, ::2]).max()
    assert err < 0.02 * np.abs(u33).max()
    # and it is not trivially so: a coarser grid S=9 deviates more
    with torch.no_grad():
        u9 = m(field(9))[0].numpy()
    assert np.abs(u9 - u65[:, ::8]).max() > err


def test_config_validation():
    with pytest.raises(ValueError, match="receptive field"):
        OperatorConfig(window=10, temporal_dilations=(1, 2, 4))
    with pytest.raises(ValueError, match="n_modes"):
        OperatorConfig(n_s=8, n_modes=8)
    with pytest.raises(ValueError, match="activation"):
        OperatorConfig(activation="relu")
    with pytest.raises(ValueError, match="unknown key"):
        OperatorConfig.from_dict({"widht": 3})
    with pytest.raises(ValueError, match="max_delta_phase_rad"):
        OperatorConfig(max_delta_phase_rad=0.0)
    cfg = OperatorConfig(width=64, temporal_dilations=(1, 2))
    assert OperatorConfig.from_dict(cfg.to_dict()) == cfg


def test_recurrent_baseline_zero_init_and_streaming():
    from snakeop.operator.recurrent import RecurrentConfig, RecurrentPolicy

    cfg = RecurrentConfig(hidden=16, max_delta_phase_rad=0.3)
    torch.manual_seed(0)
    m = RecurrentPolicy(cfg)
    x = torch.randn(2, 12, 32, 20)
    assert torch.count_nonzero(m(x)) == 0 and m(x).shape == (2, 3, 15)
    with torch.no_grad():
        m.head.weight.normal_(0, 3.0)
        full = m(x)
        h = m.init_state(2)
        for t in range(20):
            u, h = m.step(x[..., t], h)
    torch.testing.assert_close(u, full, atol=1e-6, rtol=1e-5)
    assert torch.all(full[:, 1].abs() <= 0.3) and full[:, 1].abs().max() > 0.25


def test_raw_is_the_pre_saturation_output():
    m = _random_model(OperatorConfig(width=8), scale=5.0)
    x = torch.randn(2, 12, 32, 20)
    b = torch.tensor(m.config.bounds)[None, :, None]
    torch.testing.assert_close(m(x), torch.tanh(m.raw(x)) * b)


@pytest.mark.parametrize("window, kernel", [(96, 3), (40, 3), (96, 5), (21, 2)])
def test_window_dilations_reach_as_far_as_the_window_allows(window, kernel):
    dil = dilations_for_window(window, kernel)
    cfg = OperatorConfig(width=8, window=window, temporal_dilations=dil, temporal_kernel=kernel)
    rf = cfg.receptive_field
    assert window - (kernel - 1) < rf <= window  # one more step of dilation would not fit
    # the reach measured on the network: the oldest tick inside changes the output, older do not
    m = _random_model(cfg)
    x = torch.randn(1, 12, 32, window)
    base = m(x)
    x2 = x.clone()
    x2[..., window - rf] += 5.0
    assert (m(x2) - base).abs().max() > 1e-6
    if rf < window:
        x3 = x.clone()
        x3[..., : window - rf] += 5.0
        assert torch.equal(m(x3), base)


def test_the_scale_window_spans_a_cycle_of_the_shipped_nominal():
    period_ticks = 80.0 * 2 * np.pi / shipped_nominal().omega_rad_s  # ticks a cycle at 80 Hz
    cfg = OperatorConfig(width=8, window=96, temporal_dilations=dilations_for_window(96))
    assert cfg.receptive_field >= period_ticks  # 95 ticks >= 82.5
