"""On-device image augmentation of training batches, as openpi's for LIBERO.

openpi (`models/model.py: preprocess_observation`, train=True) augments every camera but the
wrist's by a random crop of 95% of each side resized back and a rotation of up to ±5°, and every
camera by colour jitter (brightness 0.3, contrast 0.4, saturation 0.5; augmax.ColorJitter). Here
the crop, resize and rotation are one affine warp with bilinear sampling (zeros outside the
image), and the jitter applies brightness, contrast, saturation in that order. Each image's
draws come from its example's key: a batch's augmentation is a function of (seed, step, index)
as its noise is (train/step.py). Evaluation never augments.
"""
import jax
import jax.numpy as jnp

from freqfm_jax import embodiment

CROP = 0.95  # kept fraction of each side
MAX_ROTATION_DEG = 5.0
BRIGHTNESS, CONTRAST, SATURATION = 0.3, 0.4, 0.5
_GRAY = jnp.array([0.299, 0.587, 0.114])  # ITU-R 601 luma, as augmax's grayscale


def _warp(key, image):
    """Random crop (CROP of each side, anywhere inside) + resize + rotation about the centre:
    image float [S, S, 3] -> [S, S, 3]."""
    size = image.shape[0]
    k_x, k_y, k_angle = jax.random.split(key, 3)
    margin = (1.0 - CROP) * size
    offset = jnp.stack([jax.random.uniform(k_y, (), maxval=margin),
                        jax.random.uniform(k_x, (), maxval=margin)])
    angle = jnp.deg2rad(jax.random.uniform(k_angle, (), minval=-MAX_ROTATION_DEG,
                                           maxval=MAX_ROTATION_DEG))
    centre = (size - 1) / 2.0
    rows, cols = jnp.meshgrid(jnp.arange(size, dtype=jnp.float32),
                              jnp.arange(size, dtype=jnp.float32), indexing="ij")
    # Output pixel -> rotated about the centre -> scaled into the crop window.
    r, c = rows - centre, cols - centre
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    r, c = cos * r - sin * c, sin * r + cos * c
    r = offset[0] + (r + centre) * CROP
    c = offset[1] + (c + centre) * CROP
    channels = [jax.scipy.ndimage.map_coordinates(image[..., ch], [r, c], order=1,
                                                  mode="constant", cval=0.0)
                for ch in range(image.shape[-1])]
    return jnp.stack(channels, axis=-1)


def _jitter(key, image):
    """Colour jitter of image float [S, S, 3] in [0, 1] -> [S, S, 3] in [0, 1]."""
    k_b, k_c, k_s = jax.random.split(key, 3)
    factor = lambda k, amount: jax.random.uniform(k, (), minval=1 - amount,  # noqa: E731
                                                  maxval=1 + amount)
    image = jnp.clip(image * factor(k_b, BRIGHTNESS), 0.0, 1.0)
    mean = jnp.mean(image @ _GRAY)
    image = jnp.clip((image - mean) * factor(k_c, CONTRAST) + mean, 0.0, 1.0)
    gray = (image @ _GRAY)[..., None]
    return jnp.clip((image - gray) * factor(k_s, SATURATION) + gray, 0.0, 1.0)


def augment_images(key, images):
    """One example's cameras: key, uint8 [cameras, S, S, 3] -> uint8 [cameras, S, S, 3]."""
    out = []
    for cam in range(images.shape[0]):
        k_warp, k_jitter = jax.random.split(jax.random.fold_in(key, cam))
        image = images[cam].astype(jnp.float32) / 255.0
        if cam != embodiment.WRIST_CAMERA_INDEX:
            image = _warp(k_warp, image)
        image = _jitter(k_jitter, image)
        out.append(jnp.round(image * 255.0).astype(jnp.uint8))
    return jnp.stack(out)
