"""assets (see DESIGN.md)."""
