"""The ``ceda`` command line."""
