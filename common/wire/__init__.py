"""What travels between roles: key expressions, messages and the Zenoh session set-up."""
