"""Publishing label frames over zenoh (sink kind "zenoh") and the wire schema they follow.

- schema.py: key expressions, encodings, attachments and payload encode/decode (pure; no zenoh);
- render.py: the images and numbers derived from a frame (masked depth, overlay, class fractions);
- stats.py: the 1 Hz stats document, accumulated from the frames a sink sees;
- session.py: building a zenoh session config from our settings (zenoh imported lazily);
- publisher.py: the sink itself.

The schema is documented in docs/zenoh-schema.md; a client needs only that document.
"""
