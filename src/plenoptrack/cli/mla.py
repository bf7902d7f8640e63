"""CLI verbs (being written)."""


def register(app):
    pass
