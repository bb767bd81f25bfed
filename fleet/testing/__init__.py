"""Test tooling shipped with the package: chaos runs (:mod:`.chaos`) and malformed traffic (:mod:`.fuzzing`).

Not used by the fleet at run time; ``scripts/chaos.py``, ``scripts/fuzz_fleet.py`` and the tests import it.
"""
