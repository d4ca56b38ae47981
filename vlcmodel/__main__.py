"""`python -m vlcmodel ...` (what torchrun runs: `torchrun --nproc-per-node 8 -m vlcmodel train ...`)."""

from vlcmodel.cli import main

main()
