"""What the success classifier reads (frames, the TCP's height, the wrench): frames files with
and without proprioception, old images-only classifier files, and the challenge's gate on the
true-positive rate of every category with positives."""

import json

import numpy as np
import pytest
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save

from hil.codec import safetensors_metadata
from hil.config import ChallengeLimits
from hil.rewards import challenge
from hil.rewards.challenge import CHALLENGE_CATEGORIES, run_challenge
from hil.rewards.classifier import (ClassifierInputError, RewardCNN, TrainConfig, load_classifier, save_classifier,
                                    scores, train_classifier)
from hil.rewards.frames import PROPRIO_FIELDS, FrameSet, proprio_of


def _frames(n: int, proprio: bool, categories=None) -> FrameSet:
    rng = np.random.default_rng(0)
    label = (np.arange(n) % 4 == 0).astype(np.uint8)
    category = np.where(label == 1, 0, 4).astype(np.uint8)
    return FrameSet((rng.random((n, 2, 16, 16, 3)) * 255).astype(np.uint8), label, category,
                    np.arange(n, dtype=np.int64) // 4, np.arange(n, dtype=np.int64) % 4, np.zeros(n, np.float32),
                    **({"categories": categories} if categories else {}),
                    proprio=rng.normal(size=(n, len(PROPRIO_FIELDS))).astype(np.float32) if proprio else None)


def test_proprio_of_picks_the_tcp_height_and_the_wrench_from_the_state():
    from hil.cell.layout import STATE_DIM, state_slice

    state = np.arange(2 * STATE_DIM, dtype=np.float32).reshape(2, STATE_DIM)
    p = proprio_of(state)
    assert p.shape == (2, 7) and p.dtype == np.float32
    np.testing.assert_array_equal(p[:, 0], state[:, state_slice("tcp_pos").start + 2])
    np.testing.assert_array_equal(p[:, 1:], state[:, state_slice("wrench")])


def test_frames_keep_their_proprioception_through_save_subset_and_concat(tmp_path):
    data = _frames(16, proprio=True)
    data.save(tmp_path / "f.safetensors")
    back = FrameSet.load(tmp_path / "f.safetensors")
    np.testing.assert_array_equal(back.proprio, data.proprio)
    assert back.data_hash() == data.data_hash() != _frames(16, proprio=False).data_hash()
    np.testing.assert_array_equal(back.subset(back.label == 1).proprio, data.proprio[data.label == 1])
    assert FrameSet.concat([data, data]).proprio.shape == (32, 7)
    assert FrameSet.concat([data, _frames(8, proprio=False)]).proprio is None  # not half of it


def test_frames_without_proprioception_are_refused_for_a_height_classifier_before_training():
    old = _frames(32, proprio=False)
    with pytest.raises(ClassifierInputError, match="no proprioception.*reward collect` again"):
        train_classifier(old, TrainConfig(epochs=1, inputs="images+height"))
    model, card = train_classifier(old, TrainConfig(epochs=1, inputs="images"))
    assert card.inputs == "images" and model.columns == [] and scores(model, old).shape == (32,)
    with pytest.raises(ClassifierInputError, match="must be one of"):
        train_classifier(_frames(32, proprio=True), TrainConfig(epochs=1, inputs="images+x"))


def test_a_height_classifier_round_trips_and_an_old_images_only_file_still_loads(tmp_path):
    data = _frames(32, proprio=True)
    model, card = train_classifier(data, TrainConfig(epochs=1, width=4, inputs="images+height"))
    path = save_classifier(model, card, tmp_path / "c.safetensors")
    back, back_card = load_classifier(path)
    assert back_card.inputs == "images+height" and back_card.proprio_fields == ("tcp_height_m",)
    np.testing.assert_allclose(scores(back, data), scores(model, data), rtol=1e-6)
    assert float(back.proprio_std[0]) == pytest.approx(float(data.proprio[:, 0].std()), rel=0.2)  # stored, not 1
    with pytest.raises(ClassifierInputError, match="reads 1 proprioceptive"):
        back.probability(data.images[:2])

    # a classifier file from before proprioception: its card has neither field, its weights the old layout
    old, old_card = train_classifier(data, TrainConfig(epochs=1, width=4, inputs="images"))
    save_classifier(old, old_card, tmp_path / "old.safetensors")
    blob = (tmp_path / "old.safetensors").read_bytes()
    card = json.loads(safetensors_metadata(blob)["card"])
    for key in ("inputs", "proprio_fields"):
        card.pop(key)
    (tmp_path / "old.safetensors").write_bytes(safetensors_save(safetensors_load(blob), metadata={"card": json.dumps(card)}))
    loaded, loaded_card = load_classifier(tmp_path / "old.safetensors")
    assert loaded_card.inputs == "images" and loaded.proprio_dim == 0
    np.testing.assert_allclose(loaded.probability(data.images), old.probability(data.images), rtol=1e-6)


def test_the_challenge_refuses_a_classifier_that_misses_one_categorys_successes(monkeypatch):
    n = 8 * len(CHALLENGE_CATEGORIES)
    data = _frames(n, proprio=True, categories=CHALLENGE_CATEGORIES)
    category = (np.arange(n) // 8).astype(np.uint8)  # eight frames a category, two of them successes
    data = FrameSet(data.images, data.label, category, data.episode, data.step, data.depth_m,
                    categories=CHALLENGE_CATEGORIES, proprio=data.proprio)
    shift = CHALLENGE_CATEGORIES.index("camera_shift")
    perfect = data.label.astype(np.float32)
    missing = np.where(category == shift, 0.0, perfect)  # no false positive anywhere, no moved-camera success found
    model = RewardCNN(4, "images+height")
    for probs, admitted in ((perfect, True), (missing, False)):
        monkeypatch.setattr(challenge, "scores", lambda _model, _data, p=probs: p)
        result = run_challenge(model, 0.5, data, ChallengeLimits())
        assert result["admitted"] is admitted
        row = result["categories"]["camera_shift"]
        assert row["fpr"] == 0.0 and row["tpr_limit"] == ChallengeLimits().min_tpr
        assert row["pass"] is admitted and row["tpr"] == (1.0 if admitted else 0.0)
        assert result["categories"]["partial"]["tpr_limit"] is None or result["categories"]["partial"]["positives"]
    with pytest.raises(ValueError, match="build it again"):  # a saved set from before sensor_drift
        run_challenge(model, 0.5, _frames(8, proprio=True, categories=CHALLENGE_CATEGORIES[:-1]), ChallengeLimits())
