import sys

try:
    from .cli import main
except KeyboardInterrupt:  # Ctrl-C while Python is still starting
    print("refnlos: interrupted", file=sys.stderr)
    raise SystemExit(130)

raise SystemExit(main())
