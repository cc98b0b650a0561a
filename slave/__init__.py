"""Slave stations; importing the package registers its station factory with the runtime."""

from teleop.slave import station as _station  # noqa: F401  (registers the factory)
