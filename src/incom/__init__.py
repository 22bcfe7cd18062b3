"""InCoM: intent-driven perception and structured coordination for mobile manipulation."""

__version__ = "0.1.0"
