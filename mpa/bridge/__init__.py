"""HUGSIM's AD-client protocol over named pipes, both directions."""
