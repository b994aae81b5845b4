"""The lake's file layer: paths, file entries, staging, atomic moves into place, fault points and
process liveness. Below the catalog: it knows files, never versions."""
