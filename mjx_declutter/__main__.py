"""``python -m mjx_declutter`` is ``python -m mjx_declutter.train``."""
from mjx_declutter.train import main

main()
