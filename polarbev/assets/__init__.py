"""Files shipped with the package: ``demo_tiny.pt``, the checkpoint ``polarbev demo`` uses by default."""
