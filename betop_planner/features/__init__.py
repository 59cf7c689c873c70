"""Scene -> fixed-size arrays in the ego frame, and collation to torch."""
