"""The learning module: contacts, primitives and the policy learned from one demonstration."""
