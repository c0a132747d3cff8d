"""RoboTTT: Test-Time-Training robot policies.

The native engine lives in ``robottt._engine`` (built from crates/py-robottt). The trainer
(``robottt.model``, ``robottt.train``) imports torch lazily, so ``import robottt`` works
without it.
"""

__version__ = "0.1.0"
