"""`calidet reproduce`: the paper's experiments, tables and figures."""
