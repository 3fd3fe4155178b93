"""Observation keys that an env backend gives and a policy reads: the LIBERO backend's cameras and
proprio, which the served VLA adapters map to their models' inputs. Both sides declare an obs_spec
with these names and the rollout runtime checks that they match."""

AGENTVIEW, WRIST, PROPRIO = "agentview", "wrist", "proprio"
PROPRIO_DIM = 8  # eef pos (3) + axis-angle of the eef quaternion (3) + 2 gripper qpos
