"""Speed of the DGC-GNN matcher on a CPU: the benchmark (:mod:`.bench`, ``dgcloc bench``) and
the process-wide allocator setting it depends on (:mod:`.allocator`), which programs opt in to.

Nothing here is imported by the model: loading and running it changes no process setting.
"""
