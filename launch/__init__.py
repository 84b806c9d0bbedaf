"""launch (see DESIGN.md)."""
