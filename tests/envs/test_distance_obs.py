"""``env.distance_obs``: each pixel's angle from where the arm stands, which the agent's motion cost depends on."""

import numpy as np
from ctgym.agents.features import SphereConvExtractor

from ctgym.envs.robotic_ct_v0 import RoboticCTEnv
from ctgym.sphere import ScoreMap


def test_distance_map_is_the_angle_from_the_pose_the_arm_reached():
    env = RoboticCTEnv(config="tiny", sample="paper-1", distance_obs=True)
    obs, _ = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    dirs = ScoreMap(env.config.sphere.loop_nside).directions()  # (npix, 3)
    rng = np.random.default_rng(0)
    seen = set()
    done = False
    while not done:
        before = obs["distance"]
        action = int(rng.choice(np.flatnonzero(env.action_masks())))
        obs, _, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs)
        seen.add(info["outcome"])
        if info["outcome"] == "acquired":
            # the arm stands at the pixel's direction (to the IK's 0.05 deg), so the map is the
            # great-circle angle from that pixel's centre
            assert obs["distance"][action] * 180.0 < 0.1
            expected = np.arccos(np.clip(dirs @ dirs[action], -1, 1)) / np.pi
            np.testing.assert_allclose(obs["distance"], expected, atol=0.1 / 180.0)
        elif info["outcome"] == "unreachable":
            np.testing.assert_array_equal(obs["distance"], before)  # the arm did not move
        done = terminated or truncated
    assert {"acquired", "unreachable"} <= seen


def test_the_extractor_reads_the_distance_map_as_a_pixel_channel():
    with_distance = RoboticCTEnv(config="tiny", sample="paper-1", distance_obs=True).observation_space
    plain = RoboticCTEnv(config="tiny", sample="paper-1").observation_space
    assert "distance" not in plain.spaces
    ext, ext_plain = SphereConvExtractor(with_distance, channels=4), SphereConvExtractor(plain, channels=4)
    assert ext.pixel_keys == [*ext_plain.pixel_keys, "distance"]
    assert ext.scalar_keys == ext_plain.scalar_keys == ["budget_used", "time_used"]
    assert ext.features_dim == ext_plain.features_dim
