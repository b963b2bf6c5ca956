"""The simulated world the law is judged in: the plant, people and their motion,
pose references, one closed-loop rollout and its metrics."""
