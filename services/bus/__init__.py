"""Bus plumbing: Zenoh sessions and adapters (session), the router process, and the prior client."""
