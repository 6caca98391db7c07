"""viewimag: View-Imagination, visuomotor RL that imagines an extra camera view it chooses."""

from viewimag.gl import configure_gl

configure_gl()

__version__ = "0.1.0"
