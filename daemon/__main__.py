import sys

try:
    from daemon.cli import main
except KeyboardInterrupt:  # Ctrl-C while the command line loads: no traceback
    sys.stderr.write("coolserve: interrupted\n")
    sys.exit(130)

sys.exit(main())
