"""Reading and writing trees and meshes."""
