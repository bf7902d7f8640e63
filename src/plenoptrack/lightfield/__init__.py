"""Light-field decoding, perspective views, refocusing (being written)."""
