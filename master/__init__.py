"""Master stations; importing the package registers its station factory with the runtime."""

from teleop.master import station as _station  # noqa: F401  (registers the factory)
