"""Prefect flows and deployments for pepperq (thin: each task calls one ``pepperq.pipeline`` function).

pepperq never imports this package; it imports pepperq. See ``flows/README.md``.
"""
