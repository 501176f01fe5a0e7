"""Episode records: our own format and HUGSIM's export format."""
