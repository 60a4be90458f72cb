"""Complex layers in real arithmetic (SPEC §2): equal to the torch.complex64 computation."""

import pytest
import torch

from meped_rl.modules import ComplexActivation, ComplexLinear, ComplexMLP


def as_complex(x):
    return torch.complex(x[..., 0], x[..., 1])


def test_complex_linear_equals_complex64_product():
    torch.manual_seed(0)
    layer = ComplexLinear(5, 3)
    x = torch.randn(4, 2, 5, 2)
    w = torch.complex(layer.weight_real, layer.weight_imag)
    b = torch.complex(layer.bias_real, layer.bias_imag)
    expected = as_complex(x) @ w.T + b
    assert torch.allclose(as_complex(layer(x)), expected, atol=1e-6)
    no_bias = ComplexLinear(5, 3, bias=False)
    w = torch.complex(no_bias.weight_real, no_bias.weight_imag)
    assert torch.allclose(as_complex(no_bias(x)), as_complex(x) @ w.T, atol=1e-6)


def test_activations():
    h = torch.randn(7, 4, 2)
    assert torch.equal(ComplexActivation("split_tanh", 4)(h), torch.tanh(h))
    assert torch.equal(ComplexActivation("split_relu", 4)(h), torch.relu(h))
    mod = ComplexActivation("modrelu", 4)
    with torch.no_grad():
        mod.modrelu_bias.fill_(-0.5)
    out = as_complex(mod(h).detach())
    zc = as_complex(h)
    kept = zc.abs() > 0.5
    # modReLU keeps the phase and shrinks the modulus by the bias; below it, zero
    assert torch.allclose(torch.angle(out[kept]), torch.angle(zc[kept]), atol=1e-5)
    assert torch.allclose(out[kept].abs(), zc[kept].abs() - 0.5, atol=1e-4)
    assert float(out[~kept].abs().max()) == 0.0
    assert torch.isfinite(mod(torch.zeros(1, 4, 2))).all()
    with pytest.raises(ValueError, match="activation"):
        ComplexActivation("zrelu", 4)


def test_complex_mlp_shapes_and_linear_layers():
    mlp = ComplexMLP(6, [8, 5], 3)
    assert mlp(torch.randn(2, 9, 6, 2)).shape == (2, 9, 3, 2)
    assert sum(isinstance(m, ComplexLinear) for m in mlp.modules()) == 3


@pytest.mark.parametrize("activation", ["split_tanh", "split_relu", "modrelu"])
def test_flat_layout_is_the_same_mlp(activation):
    """forward_flat on [Re | Im] and real() give the (..., F, 2) forward's numbers (modReLU's bias set non-zero)."""
    torch.manual_seed(0)
    mlp = ComplexMLP(6, [8, 5], 3, activation)
    for m in mlp.modules():
        if isinstance(m, ComplexActivation) and m.modrelu_bias is not None:
            m.modrelu_bias.data.normal_()
    x = torch.randn(4, 7, 6, 2)
    y = mlp(x)
    flat = mlp.forward_flat(torch.cat((x[..., 0], x[..., 1]), dim=-1))
    torch.testing.assert_close(torch.stack((flat[..., :3], flat[..., 3:]), dim=-1), y)
    torch.testing.assert_close(mlp.real(x), y[..., 0])
