"""JAX augmentation against TensorFlow's tf.image ops (what dlimp / OpenVLA run)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from evla_jax.data import augment as A
from evla_jax.data._tf import tf as _tf


# One compiled function per op keeps this file fast on 2 CPU cores (eager JAX compiles every
# primitive separately).
_augment = jax.jit(A.augment)
_params = jax.jit(jax.vmap(lambda k: A.sample_params(k, A.AugmentConfig())))
_crop = jax.jit(jax.vmap(A.crop_and_resize, in_axes=(0, 0, None)), static_argnums=2)
_colour = jax.jit(lambda x, f, d: dict(
    hsv=A.rgb_to_hsv(x), rgb=A.hsv_to_rgb(A.rgb_to_hsv(x)), contrast=A.adjust_contrast(x, f),
    saturation=A.adjust_saturation(x, f), hue=A.adjust_hue(x, d), brightness=A.adjust_brightness(x, d)))


@pytest.fixture(scope="module")
def tf():
    return _tf()


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).random((3, 24, 32, 3)).astype(np.float32)


def test_colour_ops_match_tf(tf, images):
    for f, d in ((0.8, -0.05), (1.2, 0.03)):
        o = _colour(images, f, d)
        np.testing.assert_allclose(o["hsv"], tf.image.rgb_to_hsv(images), atol=1e-6)
        np.testing.assert_allclose(o["rgb"], images, atol=2e-6)
        np.testing.assert_allclose(o["contrast"], tf.image.adjust_contrast(images, f), atol=1e-6)
        np.testing.assert_allclose(o["saturation"], tf.image.adjust_saturation(images, f), atol=2e-6)
        np.testing.assert_allclose(o["hue"], tf.image.adjust_hue(images, d), atol=2e-6)
        np.testing.assert_allclose(o["brightness"], tf.image.adjust_brightness(images, d), atol=1e-7)


def test_crop_and_resize_matches_tf(tf, images):
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [0.05, 0.02, 0.98, 0.91], [0.3, 0.1, 0.6, 0.9]], np.float32)
    for out_hw in ((24, 32), (16, 40)):
        ref = tf.image.crop_and_resize(images, boxes, [0, 1, 2], out_hw).numpy()
        ours = _crop(images, boxes, out_hw)
        np.testing.assert_allclose(ours, ref, atol=1e-5)
    s = np.sqrt(0.9)
    o = (1 - s) / 2
    ref = tf.image.crop_and_resize(images, [[o, o, o + s, o + s]] * 3, [0, 1, 2], (24, 32)).numpy()
    np.testing.assert_allclose(jax.jit(A.center_crop)(images), np.clip(ref, 0, 1), atol=1e-5)


def test_full_augmentation_is_openvla_order_in_tf(tf, images):
    """augment() == TF ops applied one by one in dlimp's augment_order, clipped after each."""
    key = jax.random.key(7)
    out = np.asarray(_augment(images, key))
    params = jax.tree.map(np.asarray, _params(jax.random.split(key, len(images))))
    for i in range(len(images)):
        p = {name: v[i] for name, v in params.items()}
        x = tf.image.crop_and_resize(images[i:i + 1], p["box"][None], [0], (24, 32))
        x = tf.clip_by_value(x, 0, 1)
        x = tf.clip_by_value(tf.image.adjust_brightness(x, p["brightness"]), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_contrast(x, p["contrast"]), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_saturation(x, p["saturation"]), 0, 1)
        x = tf.clip_by_value(tf.image.adjust_hue(x, p["hue"]), 0, 1)
        np.testing.assert_allclose(out[i], x.numpy()[0], atol=2e-5)


def test_random_draws_cover_the_spec_ranges():
    p = _params(jax.random.split(jax.random.key(0), 2000))
    box = np.asarray(p["box"])
    side = box[:, 2] - box[:, 0]
    np.testing.assert_allclose(side * (box[:, 3] - box[:, 1]), 0.9, rtol=1e-5)  # 0.9 of the area
    assert box.min() >= 0 and box.max() <= 1 + 1e-6
    assert np.corrcoef(box[:, 0], box[:, 1])[0, 1] < 0.2  # y and x offsets drawn independently
    for name, lo, hi in (("brightness", -0.2, 0.2), ("contrast", 0.8, 1.2),
                         ("saturation", 0.8, 1.2), ("hue", -0.05, 0.05)):
        v = np.asarray(p[name])
        assert v.min() >= lo and v.max() <= hi
        assert v.min() < lo + 0.05 * (hi - lo) and v.max() > hi - 0.05 * (hi - lo)


def test_augment_is_deterministic_per_key(images):
    a = _augment(images, jax.random.key(1))
    np.testing.assert_array_equal(a, _augment(images, jax.random.key(1)))
    assert not np.allclose(a, _augment(images, jax.random.key(2)))
    assert a.dtype == jnp.float32 and float(a.min()) >= 0 and float(a.max()) <= 1
    u8 = (images * 255).astype(np.uint8)
    np.testing.assert_allclose(_augment(u8, jax.random.key(1)),
                               _augment(u8.astype(np.float32) / 255, jax.random.key(1)), atol=1e-6)


def test_jax_resize_matches_the_loaders_tf_resize(tf):
    from evla_jax.data.rlds import _decoder

    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:40, 0:40]
    img = np.clip(np.stack([xx * 6, yy * 6, (xx + yy) * 3], -1) + rng.integers(0, 30, (40, 40, 3)), 0, 255)
    blob = tf.io.encode_png(img.astype(np.uint8)).numpy()
    loader = _decoder(56)([blob])
    ours = np.asarray(jax.jit(A.resize_like_loader, static_argnums=1)(_decoder(None)([blob]), 56))
    assert np.abs(loader.astype(int) - ours.astype(int)).max() <= 1
