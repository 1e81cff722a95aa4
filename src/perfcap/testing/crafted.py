"""A crafted model file's payload, for the tests that check perfcap never unpickles one."""


class Payload:
    """An object whose unpickling would run code: it would create the file named by ``path``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))
