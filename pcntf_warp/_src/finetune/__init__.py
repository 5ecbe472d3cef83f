"""End-to-end fine-tuning through the differentiable simulator (see :mod:`.train`)."""
