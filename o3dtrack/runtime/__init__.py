"""The running program: its version, and how Ctrl-C and SIGTERM are held and delivered."""
