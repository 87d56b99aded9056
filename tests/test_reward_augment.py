"""The success classifier's training-time augmentation (random shifts per camera, colour jitter):
what it does to a batch, and that inference never sees it."""

import numpy as np
import torch

from hil.rewards.classifier import RewardCNN, augment


def test_a_shift_moves_each_camera_on_its_own_within_its_range_and_nothing_else():
    x = torch.rand(3, 6, 32, 32)
    out = augment(x, np.random.default_rng(1), shift_px=3, jitter=0.0)
    padded = torch.nn.functional.pad(x, (3, 3, 3, 3), mode="replicate")
    offsets = set()
    for i in range(3):
        for k in range(2):
            cam = out[i, 3 * k:3 * k + 3]
            hits = [(dy, dx) for dy in range(7) for dx in range(7)
                    if torch.equal(cam, padded[i, 3 * k:3 * k + 3, dy:dy + 32, dx:dx + 32])]
            assert hits, (i, k)  # a crop of the padded camera at an offset within ±3 px
            offsets.add(hits[0])
    assert len(offsets) > 1  # cameras and samples shift independently


def test_jitter_changes_colours_within_range_and_inference_is_untouched():
    x = torch.rand(4, 6, 16, 16) * 0.5 + 0.25
    out = augment(x, np.random.default_rng(2), shift_px=0, jitter=0.4)
    assert out.shape == x.shape and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    means = out.view(8, 3, 16, 16).mean(dim=(1, 2, 3)) / x.view(8, 3, 16, 16).mean(dim=(1, 2, 3))
    assert float(means.std()) > 0.02  # each camera of each sample got its own brightness
    assert torch.equal(augment(x, np.random.default_rng(3), 0, 0.0), x)  # off: the batch as it was
    model = RewardCNN(8)
    images = (np.random.default_rng(4).random((2, 2, 16, 16, 3)) * 255).astype(np.uint8)
    np.testing.assert_array_equal(model.probability(images), model.probability(images))  # no augmentation there
