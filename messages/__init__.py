"""messages (see DESIGN.md)."""
