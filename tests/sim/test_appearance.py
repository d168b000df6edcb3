"""Appearance: corpus draws never reach a test condition, only looks change, canonical restores."""

import numpy as np
import pytest

pytest.importorskip("metaworld")

from controlvla_jax.sim import appearance, env as env_lib  # noqa: E402


def test_corpus_draws_keep_out_of_every_test_condition():
  rng = np.random.default_rng(0)
  draws = [appearance.draw(rng, 3) for _ in range(2000)]
  hues = np.array([h for d in draws for h in d.object_hues])
  for grade in appearance.TEST_HUES:
    for g in (grade, 360 - grade):
      gap = np.minimum(np.abs(hues - g), 360 - np.abs(hues - g))
      assert gap.min() >= appearance.HUE_MARGIN
  families = {d.table.family for d in draws}
  assert families == set(appearance.TRAIN_TABLES)
  assert not families & set(appearance.HELD_OUT_TABLES)
  again = [appearance.draw(np.random.default_rng(0), 3) for _ in range(1)]
  assert again[0] == draws[0]  # a pure function of the generator
  assert appearance.Appearance.from_json(draws[5].to_json()) == draws[5]
  c = appearance.condition("object_hue_90", 3)
  assert c.object_hues == (90.0, 0.0, 0.0)  # the manipulated object alone
  with pytest.raises(ValueError, match="object_hue_30"):
    appearance.condition("object_hue_45", 3)


def test_only_looks_change_and_canonical_restores():
  with env_lib.MetaWorldEnv("bin-picking-v3", image_size=48, seed=3) as env:
    first = env.reset(seed=3)
    base_wrist, base_ext = first["wrist_image_left"].copy(), first["exterior_image_1_left"].copy()
    action = np.array([0.3, -0.2, 0.1, 0.5])
    canonical_after = env.step(action).obs
    for name in ("object_hue_180", "table_marble"):
      env.set_appearance(appearance.condition(name, len(env.object_names)))
      obs = env.reset(seed=3)
      assert np.abs(obs["exterior_image_1_left"].astype(int) - base_ext).max() > 40, name
      np.testing.assert_array_equal(obs["object_masks"], first["object_masks"])
      after = env.step(action).obs
      np.testing.assert_array_equal(
        after["cartesian_position"], canonical_after["cartesian_position"]
      )
    env.set_appearance(appearance.draw(np.random.default_rng(1), len(env.object_names)))
    drawn = env.reset(seed=3)
    assert np.abs(drawn["exterior_image_1_left"].astype(int) - base_ext).max() > 40
    env.set_appearance(appearance.CANONICAL)
    back = env.reset(seed=3)
    np.testing.assert_array_equal(back["wrist_image_left"], base_wrist)
    np.testing.assert_array_equal(back["exterior_image_1_left"], base_ext)


def test_a_graded_condition_by_name_is_an_evaluation_perturbation():
  with env_lib.MetaWorldEnv("bin-picking-v3", image_size=32, perturbation="object_hue_90") as env:
    named = env.reset(seed=3)
    assert env.appearance == appearance.condition("object_hue_90", 3)
    env.set_appearance(appearance.CANONICAL)
    plain = env.reset(seed=3)
  assert np.abs(named["wrist_image_left"].astype(int) - plain["wrist_image_left"]).max() > 40
  np.testing.assert_array_equal(named["object_masks"], plain["object_masks"])
  with pytest.raises(ValueError, match="object_color"):
    env_lib.MetaWorldEnv("bin-picking-v3", image_size=32, perturbation="object_hue_45")
