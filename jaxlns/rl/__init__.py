"""Learned region-sequence policies (the report's §3.5–3.7): a functional MDP (:mod:`.env`),
Flax networks (:mod:`.networks`), REINFORCE, PPO, TRPO and imitation learners, the training
driver (:mod:`.train`) and the ``policy`` planning method (:mod:`.policy`)."""
