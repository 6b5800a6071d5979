"""Learned region-sequence policies (the report's §3.5–3.7): a functional MDP (:mod:`.family_mdp`),
Flax networks (:mod:`.networks`), REINFORCE, PPO, TRPO and imitation learners, the training
driver (:mod:`.train`) and the ``policy`` planning method (:mod:`.policy`).

Map policies (one map, many start/goal queries): the map and its queries (:mod:`.map`), the
route MDP (:mod:`.route_mdp`), training on a map (:mod:`.map_train`) and the fast queries
(:mod:`.map_policy`)::

    pol = jaxlns.rl.load_policy("map.ckpt")
    plan = jaxlns.solve(query, "policy", policy=pol, time_limit=0.02, certify=False)
"""

__all__ = ["load_policy"]


def load_policy(path):
    """:func:`jaxlns.rl.policy.load_policy`: the policy of a checkpoint (a family or a map
    policy), imported on first use (JAX, flax)."""
    from jaxlns.rl.policy import load_policy as load

    return load(path)
