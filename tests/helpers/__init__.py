"""Builders the tests share: tiny checkpoints, bags, scenes, file headers, the CLI environment."""
