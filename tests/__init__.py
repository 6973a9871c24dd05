"""The test suite; shared helpers in tests.fixtures, imported as `from tests.fixtures import tiny_sim`."""
