"""optax AdamW with linear warmup + cosine decay, global-norm clipping, and EMA of parameters.

The learned log-scales s[k,d] get Adam of their own learning rate (`optim.log_scale_lr`), on the
same warmup + cosine shape: at the model's rate Adam moves s by at most ~lr per step, far too
little to reach the inner optimum s* = log E[l_bar] of eq. (adaptive_loss) (docs/decisions.md,
"Training").
"""
import jax
import jax.numpy as jnp
import optax

# The learned Kendall log-scales s[k,d] (eq. adaptive_loss) live under this key of the params.
LOG_SCALE_KEY = "log_scale"


def learning_rate_schedule(optim_cfg, total_steps: int, peak=None) -> optax.Schedule:
    """Linear warmup to `peak` (default optim.lr), cosine decay to peak * end_lr_ratio."""
    peak = optim_cfg.lr if peak is None else peak
    decay_steps = max(int(total_steps), int(optim_cfg.warmup_steps) + 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak,
        warmup_steps=int(optim_cfg.warmup_steps),
        decay_steps=decay_steps,
        end_value=peak * optim_cfg.end_lr_ratio,
    )


def weight_decay_mask(params):
    """Decay matrices of the model only: never biases, norm scales, or the log-scales s[k,d].

    s is a likelihood scale, not a weight: decaying it would pull the adaptive weights exp(-s)
    towards 1 and bias the inner optimum s* = log E[l_bar] of eq. (adaptive_loss).
    """

    def decay(path, leaf):
        top = path[0].key if hasattr(path[0], "key") else str(path[0])
        return top != LOG_SCALE_KEY and jnp.ndim(leaf) >= 2

    return jax.tree_util.tree_map_with_path(decay, params)


def param_labels(params):
    """"log_scale" for s[k,d], "model" for every other leaf (the keys of make_optimizer's parts)."""
    def label(path, _):
        top = path[0].key if hasattr(path[0], "key") else str(path[0])
        return LOG_SCALE_KEY if top == LOG_SCALE_KEY else "model"

    return jax.tree_util.tree_map_with_path(label, params)


def log_scale_lr(optim_cfg) -> float:
    """optim.log_scale_lr; absent (a config from before the field existed) it is optim.lr."""
    return float(optim_cfg.get("log_scale_lr", optim_cfg.lr))


def make_optimizer(optim_cfg, total_steps: int) -> optax.GradientTransformation:
    """Clipping over the whole gradient, then AdamW on the model and Adam (no decay) on s.
    With optim.log_scale_lr == optim.lr this is the single AdamW of both, update for update."""
    adam = dict(b1=optim_cfg.b1, b2=optim_cfg.b2)
    return optax.chain(
        optax.clip_by_global_norm(optim_cfg.clip_norm),
        optax.multi_transform(
            {
                "model": optax.adamw(learning_rate_schedule(optim_cfg, total_steps), **adam,
                                     weight_decay=optim_cfg.weight_decay,
                                     mask=weight_decay_mask),
                LOG_SCALE_KEY: optax.adam(
                    learning_rate_schedule(optim_cfg, total_steps, log_scale_lr(optim_cfg)),
                    **adam),
            },
            param_labels,
        ),
    )


EMA_WARMUP = 10.0  # the decay ramps as (1 + step) / (EMA_WARMUP + step) up to its configured value


def ema_decay_at(step, decay):
    """The EMA decay after `step` updates: min(decay, (1 + step) / (10 + step)), so a short run
    does not export mostly its initial weights (0.999 ** 1000 = 37% of them otherwise)."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(decay, (1.0 + step) / (EMA_WARMUP + step))


def ema_update(ema, params, decay, step):
    """EMA of params after `step` updates (step >= 1), with the warmed-up decay."""
    d = ema_decay_at(step, decay)
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)
