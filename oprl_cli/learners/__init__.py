"""Learners: an `__init__`, `act()` and `update(batch, scheme) -> metrics`; a learner never logs."""
