"""Digitising from a running daemon: the client, point files and frame files."""
