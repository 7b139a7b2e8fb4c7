"""ROV vision companion: line errors, ground velocity and laser altitude for ArduSub."""

__version__ = "0.1.0"
