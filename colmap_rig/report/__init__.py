"""report.json / report.html and figures."""
