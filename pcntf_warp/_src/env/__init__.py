"""The closed-loop environment (batched on the Warp simulator, and as a ``gymnasium.Env``)."""
