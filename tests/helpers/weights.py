"""Weights in tests: seeded perturbation, bit-identical comparison."""


def perturb_weights(module, seed: int, scale: float = 0.05):
    """Add seeded Gaussian noise (std `scale`) to every parameter, frozen ones included, in place; returns
    `module`.

    A freshly built TidalPolicy's action head ends in zero-initialised layers, so every fresh policy turns the
    same noise into the same actions: comparing the actions of two policies says something about their weights
    only after this.
    """
    import torch

    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in module.parameters():
            param.add_(
                scale * torch.randn(param.shape, generator=generator, dtype=param.dtype).to(param.device)
            )
    return module


def assert_same_state_dict(a, b) -> None:
    """Same keys, and every tensor bit-identical (dtype and shape included)."""
    import torch

    sa, sb = a.state_dict(), b.state_dict()
    assert sorted(sa) == sorted(sb)
    different = [k for k in sa if sa[k].dtype != sb[k].dtype or not torch.equal(sa[k], sb[k])]
    assert not different, different
