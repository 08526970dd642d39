"""Agents: the sphere feature extractor and a MaskablePPO smoke run that respects the masks."""

import healpy as hp
import numpy as np
import torch
from ctgym.agents.features import SphereConvExtractor, neighbour_table

from ctgym.observation import observation_space


def test_neighbour_table_has_no_missing_entries_and_is_symmetric():
    for nside in (1, 2, 4):
        table = neighbour_table(nside)
        npix = hp.nside2npix(nside)
        assert table.shape == (npix, 9) and table.min() >= 0 and table.max() < npix
        assert np.all(table[:, 0] == np.arange(npix))
        # a neighbour's neighbours contain the pixel (HEALPix adjacency is symmetric)
        for p in range(npix):
            for q in table[p, 1:]:
                if q != p:
                    assert p in table[q]


def test_extractor_is_rotation_aware_not_constant():
    space = observation_space(48)
    ext = SphereConvExtractor(space, channels=8)
    torch.manual_seed(0)
    a = {k: torch.zeros((1, *s.shape)) for k, s in space.spaces.items()}
    b = {k: v.clone() for k, v in a.items()}
    b["score"][0, 5] = 1.0
    fa, fb = ext(a), ext(b)
    assert fa.shape == (1, ext.features_dim)
    assert not torch.allclose(fa, fb)


def test_maskable_ppo_smoke_run_respects_masks(tmp_path):
    from ctgym.agents.train import MaskedAgent, train

    from ctgym.envs.robotic_ct_v0 import RoboticCTEnv

    # invalid_action="raise": any masked action during learning fails the test.
    model = train(
        config="tiny",
        sample="paper-1",
        total_timesteps=256,
        n_steps=64,
        batch_size=32,
        channels=8,
        seed=0,
        out=tmp_path / "agent.zip",
        invalid_action="raise",
    )
    assert (tmp_path / "agent.zip").exists()
    agent = MaskedAgent(model)
    env = RoboticCTEnv(config="tiny", sample="paper-1", invalid_action="raise")
    obs, _ = env.reset(seed=11)
    for _ in range(5):
        action, _ = agent.predict(obs, deterministic=True)
        assert env.action_masks()[int(action)]
        obs, _, term, trunc, _ = env.step(int(action))
        if term or trunc:
            break
