"""Policy backends: the embedded small VLA-like family, the policy-server client, adapters."""
