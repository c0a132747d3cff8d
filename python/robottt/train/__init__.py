"""The training recipe of docs/design.md §4: sequence training over T-step windows, sequence action
forcing, TBPTT with segments of S steps, AdamW with warmup + cosine, DDP under torchrun,
checkpoint/resume, and the safetensors export (``robottt.export``).

Entry point: ``python -m robottt.train`` (see docs/training.md). The pieces, in the order
a training step uses them: :mod:`.schedule` (LR), :mod:`.forcing` (τ and noise),
:mod:`.batch` (numpy windows → tensors), :mod:`.tbptt` (one window: forward/backward per
segment), :mod:`.distributed`, :mod:`.checkpoint`, :mod:`.metrics`, :mod:`.loop` (the loop).
"""
