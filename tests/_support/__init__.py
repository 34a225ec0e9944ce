"""Helpers shared by the test folders (on the pytest path: ``from _support.net import ...``)."""
