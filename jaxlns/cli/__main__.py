from jaxlns.cli import entry

entry()
