"""The ground station: `arborseg subscribe` receives what an edge publishes over zenoh.

- monitor.py: per-stream rate and capture-to-receive latency (pure);
- station.py: the zenoh subscriber, decoding, --save;
- page.py: the live page of --serve (overlay, class fractions, fps) on 127.0.0.1.
"""
