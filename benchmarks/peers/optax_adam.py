"""Peer: tuned first-order fitting. Adam (optax) on the unstaged model, colours as they are
and log-shininess, learning rate 0.3 under a cosine decay (the best of a sweep on this case),
in one `lax.scan` of 600 steps (400 stop at 2e-5; 600 reach the float32 target limit, 2e-7)."""

import sys

import jax
import jax.numpy as jnp
import optax
from common import load, report


STEPS = 600
residual, theta0, error = load(sys.argv[1])
loss = lambda t: 0.5 * jnp.sum(residual(t) ** 2)
optimizer = optax.adam(optax.cosine_decay_schedule(0.3, STEPS))


@jax.jit
def run(theta):
    def step(carry, _):
        theta, state = carry
        updates, state = optimizer.update(jax.grad(loss)(theta), state)
        return (optax.apply_updates(theta, updates), state), None

    (theta, _), _ = jax.lax.scan(step, (theta, optimizer.init(theta)), None, STEPS)
    return theta


report(error(run(jnp.asarray(theta0))), STEPS)
