"""Library foundations: plain data types, geometry, configuration, JSON, validation, devices, Ray
networking, the chunk executor and EMA. Imports numpy, torch and Ray, nothing else of the project."""
