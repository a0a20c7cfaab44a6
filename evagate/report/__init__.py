"""Report record and its views. No JAX here: rendering a report is instant."""
