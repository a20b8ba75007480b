"""The network pieces' arithmetic (their speed is `oprl bench`'s)."""

import copy

import pytest
import torch
from torch import nn

from oprl_cli.learners.networks import CNNS, ConvStack, conv_stack, in_memory_order


@pytest.mark.parametrize("cnn", CNNS)
@pytest.mark.parametrize("channels", [1, 3])
def test_the_channels_last_conv_stack_computes_the_default_order_function(cnn, channels):
    """The same filters in the default memory order (a plain Sequential) give the same outputs, the same
    input gradients and the same filter gradients, to float rounding; the state dict is the same one."""
    torch.manual_seed(0)
    fast = conv_stack(channels, cnn)
    plain = in_memory_order(nn.Sequential(*copy.deepcopy(list(fast))), torch.contiguous_format)
    # (a filter of 1 input channel is both: the second convolution's, of 16 or 32, tells them apart)
    assert isinstance(fast, ConvStack) and fast[2].weight.is_contiguous(memory_format=torch.channels_last)
    assert plain[2].weight.is_contiguous() and not plain[2].weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.rand(7, channels, 84, 84)
    x_fast, x_plain = x.clone().requires_grad_(), x.clone().requires_grad_()
    out_fast, out_plain = fast(x_fast), plain(x_plain)
    assert out_fast.shape == out_plain.shape and torch.allclose(out_fast, out_plain, atol=1e-5)
    probe = torch.randn_like(out_plain)  # any linear read-out: the gradients of every layer are compared
    (out_fast * probe).sum().backward()
    (out_plain * probe).sum().backward()
    assert torch.allclose(x_fast.grad, x_plain.grad, atol=1e-5)
    for a, b in zip(fast.parameters(), plain.parameters(), strict=True):
        assert torch.allclose(a.grad, b.grad, rtol=1e-4, atol=1e-4)
    # a state dict saved in either order loads into the other: the same keys, shapes and values
    fresh = conv_stack(channels, cnn)
    fresh.load_state_dict(plain.state_dict())
    assert fresh[2].weight.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(fresh(x), out_plain, atol=1e-5)
