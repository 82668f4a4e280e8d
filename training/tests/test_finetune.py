import numpy as np

from deeptrack_train.data import NoiseModel, build_samples
from deeptrack_train.finetune import NoiseRange, Source, draw_batch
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


def test_a_noise_range_gives_clean_batches_at_its_share_and_scales_the_rest():
    # one straight vehicle at 20 m/s: a clean history steps exactly 4 m a 0.2 s step (no drops)
    s = build_samples(scene({1: (5.0, 0.0, 20.0, 2)}, t1=10.0))
    base = NoiseModel(p_drop=0.0, p_gap=0.0)
    rng = np.random.default_rng(0)
    draws = [draw_batch([Source(s, NoiseRange(base, 0.35, 2.0), 1.0)], 8, rng) for _ in range(400)]
    step_err = [float(np.abs(np.diff(d["ego"][..., 1].numpy(), axis=1) - 4.0).max()) for d in draws]
    clean = sum(e < 1e-4 for e in step_err) / len(draws)
    assert 0.28 < clean < 0.42
    # the others carry position errors between half and twice the base model's
    ks = [NoiseRange(base, 0.0, 2.0).draw(rng).drift_y / base.drift_y for _ in range(2000)]
    assert 0.5 <= min(ks) < 0.55 and 1.9 < max(ks) <= 2.0
    assert abs(np.mean(np.log(ks))) < 0.05  # log-uniform around the base model
    np.testing.assert_allclose(base.scaled(0.0).sigma_x, 0.0)
    assert base.scaled(0.0).p_miss == base.p_miss  # a clean tracker still misses objects
