"""poecal's shipped datasets. This folder is installed as the package data ``poecal.datasets_files``;
read it through :mod:`poecal.datasets`."""
