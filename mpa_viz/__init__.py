"""mpa_viz: the browser viewer (issue 4)."""
