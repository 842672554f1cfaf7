"""Deploying a trained run on a target embodiment: the runtime `Policy` and its factory `load`.

    from cloak_jax import policy
    pol = policy.load(run_dir, "franka_umi")        # = policy.Policy.load(run_dir, "franka_umi")
    out = pol.infer({"wrist": ..., "exterior": ..., "qpos": ..., "prompt": ...})
    pol.reset_batch(8); outs = pol.infer_batch([obs_0, ..., obs_7])   # 8 environments, one model call
    pol.last_timing                                 # ms per step of the last call (TIMING_PARTS + "total")

Modules: `runtime` (`Policy`: observation in, target actions out; never imports the training
package), `factory` (`load`: a run dir's run.json, checkpoint and normalization statistics).
"""

from cloak_jax.policy.factory import load as load
from cloak_jax.policy.runtime import OBS_KEYS as OBS_KEYS
from cloak_jax.policy.runtime import MAX_CHUNK_TIP_ERR as MAX_CHUNK_TIP_ERR
from cloak_jax.policy.runtime import Policy as Policy
from cloak_jax.policy.runtime import PolicyOutput as PolicyOutput
from cloak_jax.policy.runtime import TIMING_PARTS as TIMING_PARTS

__all__ = ["MAX_CHUNK_TIP_ERR", "OBS_KEYS", "Policy", "PolicyOutput", "TIMING_PARTS", "load"]
