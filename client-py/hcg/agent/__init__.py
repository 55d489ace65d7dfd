"""Acting with a run's networks, one batch of envs at a time: ``modes`` is the table of the
ways to act (what each evaluation row and each DAgger wave runs), ``agent`` the batched agent
that reads it, ``imagine`` the latent plans rolled forward for the pictures and the spread.

``modes`` needs no torch; ``agent`` and ``imagine`` do (the train extra)."""
