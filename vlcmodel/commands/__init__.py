"""One module per `vlcmodel` command: argument parsing only; the work lives in vlcmodel.*."""
