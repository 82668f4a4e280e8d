import numpy as np

from deeptrack_train.data import NoiseModel, build_samples
from deeptrack_train.finetune import Source, draw_batch
from helpers import scene


def test_batches_come_from_each_source_by_its_share_with_its_noise():
    # two sources: one straight vehicle each, 10 s at 10 Hz (many anchors); x tells them apart
    a = build_samples(scene({1: (5.0, 0.0, 20.0, 2)}, t1=10.0))
    b = build_samples(scene({2: (9.0, 0.0, 10.0, 3)}, t1=10.0))
    sources = [Source(a, None, 0.25), Source(b, NoiseModel(), 0.75)]
    rng = np.random.default_rng(0)
    draws = [draw_batch(sources, 4, rng) for _ in range(800)]
    from_b = [d for d in draws if abs(float(d["fut"][0, -1, 1]) - 50.0) < 5.0]  # 10 m/s: 50 m in 5 s
    assert 0.70 < len(from_b) / len(draws) < 0.80
    # a's histories are as recorded (20 m/s: 0.2 s a step), b's carry the noise model
    from_a = [d for d in draws if abs(float(d["fut"][0, -1, 1]) - 100.0) < 5.0]
    assert len(from_a) + len(from_b) == len(draws)
    np.testing.assert_allclose(np.diff(from_a[0]["ego"][0, :, 1].numpy()), 4.0, atol=1e-4)
    assert max(float(np.abs(np.diff(d["ego"][0, :, 1].numpy()) - 2.0).max()) for d in from_b) > 1e-3
