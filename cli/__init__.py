"""The ``mg`` command line."""
