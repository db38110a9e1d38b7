import pytest
import torch

from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig, ResidualGeometry


def _batch(B=64, E=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(B, E, generator=g)
    poses = torch.randn(B, 3, 9, generator=g) * 0.01
    wrench = torch.randn(B, 32, 6, generator=g) * 5
    return emb, poses, wrench


def test_shapes_and_size_match_the_paper():
    m = CompliantResidualPolicy(ResidualConfig(embed_dim=256))
    emb, poses, wrench = _batch(E=256)
    out = m.predict(emb, poses, wrench)
    assert out.shape == (64, 5, 15)
    assert 1.0e6 < m.trainable_bytes() < 4.0e6  # "~2 MB of trainable weights"
    no_force = CompliantResidualPolicy(ResidualConfig(embed_dim=256, use_force=False))
    assert no_force.predict(emb, poses).shape == (64, 5, 9)
    assert not hasattr(no_force, "force_encoder")


def test_force_encoder_is_causal_in_time():
    """Each conv output sees a disjoint past window, so the final feature depends on all 32
    samples; changing only the most recent sample must change it (it is the newest input)."""
    m = CompliantResidualPolicy(ResidualConfig(embed_dim=8)).eval()
    _, _, w = _batch(B=1, E=8)
    w2 = w.clone()
    w2[0, -1] += 10.0
    f1, f2 = m.force_encoder(w), m.force_encoder(w2)
    assert f1.shape == (1, 768)
    assert not torch.allclose(f1, f2)


@pytest.mark.parametrize("head", ["mlp", "gaussian", "flow"])
def test_each_head_learns_a_force_dependent_target(head):
    """A target that depends only on the wrench window: the force path must carry it."""
    torch.manual_seed(0)
    # A small instance keeps the test fast; the architecture is the same.
    cfg = ResidualConfig(
        embed_dim=8,
        head=head,
        dropout=0.0,
        force_channels=(8, 16, 16, 32, 64),
        hidden=64,
        flow_width=32,
    )
    m = CompliantResidualPolicy(cfg)
    emb, poses, wrench = _batch(B=256, E=8)
    target = torch.zeros(256, 5, 15)
    target[:, :, 0] = wrench[:, -8:, 2].mean(1, keepdim=True) * 0.001  # delta x from recent Fz
    target[:, :, 11] = wrench[:, :, 2].mean(1, keepdim=True)  # wrench z
    m.fit_normalizer(poses, target, wrench)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = None
    for _ in range(400):
        loss = m.loss(emb, poses, wrench, target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    # Gaussian: its mean (sampling adds the learnt spread); flow: integrate from seeded noise.
    gen = torch.Generator().manual_seed(1) if head == "flow" else None
    pred = m.predict(emb, poses, wrench, generator=gen)
    err = (pred[:, :, 11] - target[:, :, 11]).abs().mean() / target[:, :, 11].abs().mean()
    assert err < 0.35, (head, float(err), first, loss.item())


def test_flow_and_gaussian_sampling_is_seeded():
    for head in ("flow", "gaussian"):
        m = CompliantResidualPolicy(ResidualConfig(embed_dim=8, head=head)).eval()
        emb, poses, wrench = _batch(B=4, E=8)
        a = m.predict(emb, poses, wrench, generator=torch.Generator().manual_seed(7))
        b = m.predict(emb, poses, wrench, generator=torch.Generator().manual_seed(7))
        assert torch.equal(a, b)


def test_bad_config_and_missing_force():
    with pytest.raises(ValueError, match="unknown head"):
        ResidualConfig(embed_dim=8, head="tree")
    with pytest.raises(ValueError, match="force_window"):
        ResidualConfig(embed_dim=8, geometry=ResidualGeometry(force_window=20))
    with pytest.raises(ValueError, match="wrench_stride"):
        ResidualGeometry(wrench_stride=0)
    with pytest.raises(ValueError, match="whole number"):
        ResidualGeometry(frame_dt_s=1 / 37).query_ticks(0.002)
    m = CompliantResidualPolicy(ResidualConfig(embed_dim=8))
    emb, poses, _ = _batch(B=2, E=8)
    with pytest.raises(ValueError, match="wrench"):
        m.predict(emb, poses)
