"""Imported by the workers' fork server only (:func:`rl.worker.worker_context`): import torch
and the worker code once, then ``gc.freeze()`` so that the collector never writes to those
objects; the forked workers then keep sharing their pages instead of copying them."""

import gc

import rl.worker  # noqa: F401  (torch, numpy, the model, the env)

gc.freeze()
