"""Regenerate schemas/<type>.schema.json from schemas/messages.py."""

from schemas import write_all

for path in write_all():
    print(path)
