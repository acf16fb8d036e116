"""``qbfd web``: a live web page of the fleet, another zenoh client beside the diagnoser."""
