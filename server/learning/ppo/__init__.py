"""PPO (Schulman et al., 2017): an on-policy learner of a policy and a value, from rollouts of
the brain's own answers."""
