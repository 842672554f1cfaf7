"""Run by tests/test_retarget.py in a subprocess with two host devices: retargeting placed on the
second (not the default) device must run there and give the default device's result."""

from __future__ import annotations

import jax
import numpy as np

from cloak_jax import retarget as rt
from cloak_jax import robots


def main() -> None:
    assert jax.device_count() == 2, jax.devices()
    d0, d1 = jax.devices()
    src, trg = robots.load("franka_robotiq"), robots.load("franka_umi")
    q_trg = np.asarray(trg.qpos(trg.arm_home(), 0.3), np.float64)[None]
    q_prev = np.asarray(src.qpos(src.arm_home(), 0.3), np.float64)[None]
    a = rt.trg2src(trg, src, q_trg, q_prev)
    b = rt.trg2src(trg, src, q_trg, q_prev, device=d1)
    assert a.devices() == {d0} and b.devices() == {d1}, (a.devices(), b.devices())
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    r = rt.tip_residuals(trg, q_trg, src, np.asarray(b), device=d1)
    assert r.pos.devices() == {d1} and float(np.max(r.pos)) < 0.01, r
    print("RESULT ok")


if __name__ == "__main__":
    main()
