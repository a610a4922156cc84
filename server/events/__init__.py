"""Live events: the bus any process publishes to, the shared poller, the Server-Sent Events stream."""
